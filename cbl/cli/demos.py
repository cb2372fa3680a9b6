"""`cbl demos`, `cbl render`, `cbl replay`: the simulated world's demonstrations and pictures."""
from __future__ import annotations

from . import args as a


def add_parsers(sub) -> None:
    demos = sub.add_parser("demos", help="record scripted demonstrations (ManiSkill trajectory format)",
                           description="Run the scripted demonstrator on ICs seed, seed+1, ... until --num "
                           "succeed; failures and collisions are counted, not saved. Writes "
                           "OUT/trajectory.h5 and OUT/trajectory.json.")
    demos.add_argument("--task", type=a.task, required=True, help=a.TASK_HELP)
    demos.add_argument("--num", type=a.positive_int, default=30, help="demonstrations to save (default 30)")
    demos.add_argument("--seed", type=a.seed, default=0, help="first IC seed (default 0)")
    demos.add_argument("--out", required=True, help="output directory")
    demos.add_argument("--json", action="store_true", help="print the summary as JSON")
    demos.set_defaults(func=cmd_demos)

    render = sub.add_parser("render", help="render a task's initial scene to a PNG (CPU via lavapipe)")
    render.add_argument("--task", type=a.task, required=True, help=a.TASK_HELP)
    render.add_argument("--seed", type=a.seed, default=0, help="IC seed (default 0)")
    render.add_argument("--out", required=True, help="output .png")
    render.add_argument("--json", action="store_true")
    render.set_defaults(func=cmd_render)

    replay = sub.add_parser("replay", help="replay a recorded demonstration into a GIF or MP4")
    replay.add_argument("--traj", required=True, help="trajectory .h5 (or its directory)")
    replay.add_argument("--episode", type=int, default=0, help="episode id (default 0)")
    replay.add_argument("--out", required=True, help="output .gif or .mp4")
    replay.add_argument("--every", type=a.positive_int, default=2, help="render every N control steps")
    replay.add_argument("--json", action="store_true")
    replay.set_defaults(func=cmd_replay)


def cmd_demos(args) -> int:
    from actors.demo_recording import record_demos

    res = record_demos(args.task, args.num, args.seed, args.out, progress=not args.json)
    human = (f"{res['task']}: demonstrator success rate {res['success_rate']:.1%} "
             f"({res['saved']} saved of {res['attempts']} ICs; {res['failed']} failed, "
             f"{res['collided']} collided) -> {res['h5']}")
    a.print_result(res, args.json, human)
    return 0


def cmd_render(args) -> int:
    from actors.demo_recording import render_scene

    res = render_scene(args.task, args.seed, args.out)
    a.print_result(res, args.json, f"rendered {res['task']} seed {res['seed']} -> {res['out']}")
    return 0


def cmd_replay(args) -> int:
    from actors.demo_recording import replay_demo

    res = replay_demo(args.traj, args.episode, args.out, every=args.every, progress=not args.json)
    human = (f"replayed {res['task']} episode {res['episode']} ({res['frames']} frames, "
             f"success {res['success']}, recorded {res['recorded_success']}) -> {res['out']}")
    a.print_result(res, args.json, human)
    return 0 if res["success"] == res["recorded_success"] else 1
