"""`cbl bridge`: the hardware bridge's run (bridge/run.py), wired to a robot, a camera, a
policy and a run directory. `--robot twin --camera twin` runs it all on the twin
(bridge/twin.py): a second SAPIEN scene with the discrepancies of --discrepancy."""
from __future__ import annotations

import sys

from bridge.run import IC_STREAM, METHODS

from . import args as a


def add_parsers(sub) -> None:
    br = sub.add_parser(
        "bridge", help="few-shot refinement beside the robot: perceive, mirror, refine, execute",
        description="Runs --episodes episodes of the hardware bridge. Each: ArUco perception of the base, "
        "obstacle, object and tool markers; the perceived scene set into the bridge's own SAPIEN mirror; "
        "few-shot refinement of the policy there (--refine-episodes); then, for each of the skill's "
        "batches, the next poses of the refined skill checked by the safety monitor and executed. "
        "With --robot twin --camera twin the robot and scene are a second SAPIEN instance with "
        "the discrepancies of --discrepancy, rendered through a camera with textured markers. "
        "Prints per episode and in total: success, collisions, refusals, watchdog stops, perception "
        "error against the twin's ground truth, refinement time per batch.")
    br.add_argument("--task", type=a.task, required=True, help="CBL-DrawerPull-v0 | CBL-CubePushSimple-v0 | CBL-CubePushDifficult-v0 (their marker "
                    "layouts: docs/robot.md)")
    br.add_argument("--robot", required=True, help="ur-rtde://HOST (a UR5, or `cbl ursim` on HOST) or twin")
    br.add_argument("--camera", required=True, help="a camera index for OpenCV; twin; or ursim (the camera of `cbl ursim` "
                    "on the --robot host, which also puts its scene back between episodes and says how each ended)")
    br.add_argument("--intrinsics", default=None, help="K.yaml (default with --camera twin: the twin's own)")
    br.add_argument("--markers", default=None, help="M.yaml (default with --camera twin: the twin's own)")
    src = br.add_mutually_exclusive_group()
    src.add_argument("--checkpoint", default=None,
                     help="policy.pt to start from (default: the task's committed policy of --method)")
    src.add_argument("--connect", default=None, help="a live run's Zenoh endpoint (e.g. tcp/learner-host:7447): refine from its learner's "
                     "newest agent, asked for before every refinement, and publish the refinement's "
                     "transitions to that run, as an actor")
    br.add_argument("--zenoh-config", type=a.existing_file, default=None,
                    help="the Zenoh profile for --connect, e.g. DIR/zenoh/bridge.json5 of a secured run (cbl certs)")
    br.add_argument("--method", default="sac-gmm-hap", choices=METHODS,
                    help="gmm: the skill alone; else the refining method (default sac-gmm-hap)")
    br.add_argument("--episodes", type=a.positive_int, default=10, help="episodes (default 10)")
    br.add_argument("--refine-episodes", type=a.nonneg_int, default=5,
                    help="few-shot refinement episodes in the mirror per episode (default 5; 0: zero-shot)")
    br.add_argument("--discrepancy", default="table2", choices=("table2", "none"),
                    help="the twin's discrepancies: table2 (base 1.1 cm and cube 1 cm off, pixel noise, "
                    "friction 0.7x, mass 1.3x, one period of latency; on the drawer the cabinet is 1 cm off and "
                    "the drawer takes the cube's friction and mass; the default) or none")
    br.add_argument("--seed", type=a.seed, default=IC_STREAM, help=f"the twin's IC stream (default {IC_STREAM})")
    br.add_argument("--run-dir", default=None, help="where the run log and report go (default runs/bridge-<time>)")
    a.add_run_options(br, ("spool_messages", "max_message_bytes"), from_config=False)  # its link to a live run
    br.add_argument("--json", action="store_true", help="print the report as JSON")
    br.set_defaults(func=cmd_bridge)


def cmd_bridge(args) -> int:
    from bridge.run import run_bridge

    report = run_bridge(args.task, args.robot, args.camera, args.method, args.checkpoint, args.episodes,
                        args.refine_episodes, args.discrepancy, args.seed, args.intrinsics, args.markers,
                        args.run_dir, progress=not args.json and sys.stderr.isatty(), connect=args.connect,
                        zenoh_config=args.zenoh_config, link_bounds={
                            "spool_messages": args.spool_messages, "max_message_bytes": args.max_message_bytes})
    tot = report["total"]
    def pct(v):
        return "unknown" if v is None else f"{v:.0%}"
    lines = [f"bridge {report['method']} on {report['task']} ({report['robot']}): "
             f"{pct(tot['success_rate'])} success over {tot['episodes']} episodes, "
             f"{pct(tot['collision_rate'])} collisions, {tot['refusals']} refusals, "
             f"{tot['watchdog_stops']} watchdog stops, refinement {tot['refinement_seconds_per_batch']} s per batch",
             f"  timing {tot['timing_ratio']} of the mirror's, largest step {tot['max_step_mm']} mm per servo period, "
             f"{tot['servo_false']} servoL refused, {tot['robot_holds']} robot holds"]
    for role, e in tot["perception_error"].items():
        lines.append(f"  perception {role}: {e['median_mm']} mm ({e['median_xy_mm']} mm in xy), {e['median_deg']} deg")
    a.print_result(report, args.json, "\n".join(lines))
    return 0
