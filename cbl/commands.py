"""The `cbl` subcommands' handlers: each turns parsed arguments into one call of a role's
function and prints the result (JSON with --json). Parsing lives in `cli.py`."""
from __future__ import annotations

import json
from pathlib import Path

from cbl_core.errors import CBLError

from .bench.targets import TARGETS


def _print(obj, as_json: bool, human: str) -> None:
    print(json.dumps(obj) if as_json else human)


# ----------------------------------------------------------------------------- ur5
def cmd_ur5_fk(args) -> int:
    import numpy as np
    from cbl_core import ur5_kinematics as kin

    q = np.asarray(args.q, float)
    lo, hi = kin.JOINT_LOWER, kin.JOINT_UPPER
    if np.any(q < lo) or np.any(q > hi):
        raise CBLError(f"--q outside the joint limits (elbow +-pi, others +-2pi): {args.q}")
    pose = kin.fk(q).tolist()
    _print({"pose": pose}, args.json, "tool0 pose [x y z rx ry rz] (m, axis-angle rad): "
           + " ".join(f"{v:.6f}" for v in pose))
    return 0


def cmd_ur5_ik(args) -> int:
    from cbl_core import ur5_kinematics as kin

    sols = kin.ik_solutions(args.pose)
    result = {"solutions": [s.tolist() for s in sols]}
    if args.json:
        print(json.dumps(result))
    else:
        if not sols:
            print("unreachable: no IK solution inside the joint limits")
        for s in sols:
            print(" ".join(f"{v:+.6f}" for v in s))
    return 0


def cmd_ur5_urdf(args) -> int:
    from cbl_core import ur5_model
    from cbl_core.atomic import atomic_write_text

    atomic_write_text(args.out, ur5_model.urdf_text())
    print(f"wrote {args.out}")
    return 0


# ----------------------------------------------------------------------------- sim world
def cmd_demos(args) -> int:
    from actors.demo_recording import record_demos

    res = record_demos(args.task, args.num, args.seed, args.out, progress=not args.json)
    human = (f"{res['task']}: demonstrator success rate {res['success_rate']:.1%} "
             f"({res['saved']} saved of {res['attempts']} ICs; {res['failed']} failed, "
             f"{res['collided']} collided) -> {res['h5']}")
    _print(res, args.json, human)
    return 0


def cmd_render(args) -> int:
    from actors.demo_recording import render_scene

    res = render_scene(args.task, args.seed, args.out)
    _print(res, args.json, f"rendered {res['task']} seed {res['seed']} -> {res['out']}")
    return 0


def cmd_replay(args) -> int:
    from actors.demo_recording import replay_demo

    res = replay_demo(args.traj, args.episode, args.out, every=args.every, progress=not args.json)
    human = (f"replayed {res['task']} episode {res['episode']} ({res['frames']} frames, "
             f"success {res['success']}, recorded {res['recorded_success']}) -> {res['out']}")
    _print(res, args.json, human)
    return 0 if res["success"] == res["recorded_success"] else 1


def cmd_bench_sim(args) -> int:
    from .bench.sim import bench_sim

    res = bench_sim(steps=args.steps, repeats=args.repeats)
    if args.json:
        print(json.dumps(res))
        return 0
    ref_name, ref = next(iter(res["reference"].items()))
    print(f"control steps/s, one process, one thread, pd_joint_pos ({res['steps']} steps, best of {res['repeats']})")
    print(f"{'env':28s} {'steps/s':>9s} {'x ' + ref_name:>16s}  target")
    target = res["target"]  # the bench's own (cbl/bench/sim.py)
    for t, v in res["tasks"].items():
        ok = v >= target["min_steps_per_s"] and res["ratio"][t] >= target["min_ratio"]
        print(f"{t:28s} {v:9.0f} {res['ratio'][t]:16.2f}  {'ok' if ok else 'MISSED'} "
              f"(>={target['min_steps_per_s']}, >={target['min_ratio']}x)")
    print(f"{ref_name:28s} {ref:9.0f} {1.0:16.2f}  reference")
    return 0


# ----------------------------------------------------------------------------- learning
def resolve_run_args(args):
    """--resume RUN_DIR fills --task, --method and --run-dir from its checkpoint (returned,
    else None); then all three must be there. For cbl train and cbl learner."""
    checkpoint = None
    if args.resume and args.settings is not None:
        raise CBLError("--settings does not combine with --resume: a resumed run keeps the settings it started with")
    args.settings = args.settings or "project"
    if args.resume:
        from .launcher import resume_checkpoint

        checkpoint = resume_checkpoint(args.resume)
        args.task, args.method, args.run_dir = checkpoint["task"], checkpoint["method"], args.resume
    missing = [n for n in ("task", "method", "run_dir") if getattr(args, n) is None]
    if missing:
        raise CBLError("missing " + ", ".join("--" + n.replace("_", "-") for n in missing))
    return checkpoint


def finish_distributed(res: dict, args) -> int:
    """Evaluate (unless --eval-episodes 0) and print the end of a distributed run."""
    from actors.evaluation import evaluate

    if args.eval_episodes:
        res["evaluation"] = evaluate(res["task"], res["method"], res["checkpoint"], args.eval_episodes, args.seed)
    print_training_result(res, args.json)
    return 0


def cmd_train(args) -> int:
    if args.resume and args.local:
        raise CBLError("--resume continues a distributed run; it does not combine with --local")
    checkpoint = resolve_run_args(args)
    if not args.local:
        return _train_distributed(args, checkpoint)
    from .launcher import train_local

    res = train_local(args.task, args.method, args.episodes, args.seed, args.run_dir,
                      progress=not args.json, replay_capacity=args.replay_capacity, settings=args.settings)
    _print(res, args.json, f"trained {res['method']} on {res['task']} for {res['episodes']} episodes "
           f"({res['transitions']} transitions, {res['updates']} updates, {res['seconds']:.0f} s); "
           f"final training success rate {res['final_success_rate']:.0%} -> {res['checkpoint']}")
    return 0


def _train_distributed(args, checkpoint) -> int:
    from .launcher import default_actors, train_distributed

    res = train_distributed(args.task, args.method, args.actors or default_actors(), args.run_dir,
                            args.budget_episodes, args.budget_updates, args.budget_seconds,
                            listen=args.listen, seed=args.seed, progress=not args.json,
                            resume=bool(args.resume), broadcast_every=args.broadcast_every,
                            checkpoint=checkpoint, replay_capacity=args.replay_capacity,
                            spool_messages=args.spool_messages, max_message_bytes=args.max_message_mb,
                            settings=args.settings)
    return finish_distributed(res, args)


def print_training_result(res: dict, as_json: bool) -> None:
    """The end of a distributed run (cbl train, cbl learner)."""
    ev = res.get("evaluation")
    n = res.get("actors")
    actors = f" with {n} actor{'' if n == 1 else 's'}" if n else ""
    _print(res, as_json, f"trained {res['method']} on {res['task']}{actors}: "
           f"{res['episodes']} episodes, {res['transitions']} transitions, {res['updates']} updates, "
           f"weights v{res['weights_version']}, {res['actor_restarts']} restarts, {res['rejected_messages']} "
           f"rejected messages in {res['seconds']:.0f} s"
           + (f"; evaluation success {ev['success_rate']:.0%} over {ev['episodes']} ICs" if ev else "")
           + f" -> {res['checkpoint']}")


def cmd_eval(args) -> int:
    from actors.evaluation import evaluate

    res = evaluate(args.task, args.method, args.checkpoint, args.episodes, args.seed,
                   progress=not args.json)
    _print(res, args.json, f"{res['method']} on {res['task']}: success {res['success_rate']:.0%}, "
           f"collision {res['collision_rate']:.0%}, violation {res['violation_rate']:.0%} over "
           f"{res['episodes']} ICs (mean return {res['mean_return']:.2f})")
    return 0


def cmd_refine(args) -> int:
    from bridge.few_shot import refine

    res = refine(args.task, args.checkpoint, args.ic_seed, args.episodes, method=args.method, seed=args.seed)
    marks = "".join("+" if ok else "-" for ok in res["success_by_episode"])
    _print(res, args.json, f"refined on IC {res['ic_seed']} of {res['task']}: {marks} "
           f"(first success: {res['first_success'] or 'none'}) in {res['seconds']:.1f} s")
    return 0


def committed_policy(task: str) -> Path:
    return Path(__file__).resolve().parent.parent / "results" / "policies" / f"{task}-sac-gmm-hap.pt"


def cmd_bench_robot(args) -> int:
    from .bench.robot import bench_robot, report_lines

    r = bench_robot(args.seconds, args.trials, args.host, progress=not args.json)
    print(json.dumps(r) if args.json else "\n".join(report_lines(r)))
    return 0


def cmd_bench_gmr(args) -> int:
    from .bench.gmr import bench_gmr

    res = bench_gmr(args.task)
    if args.json:
        print(json.dumps(res))
        return 0
    print(f"GMR of the {res['task']} skill model (numpy, one thread, best of 3 x {res['repeats']}):")
    for k, r in res["models"].items():
        ok = r["trajectory_200_us"] <= TARGETS["gmr"]["max_trajectory_200_us"]
        print(f"  K={k}: 200-step trajectory {r['trajectory_200_us']:6.1f} us  {'ok' if ok else 'MISSED'} "
              f"(<={TARGETS['gmr']['max_trajectory_200_us']}); "
              f"single query {r['single_query_us']:5.1f} us; plain reference {r['reference_200_us']:8.0f} us; "
              f"max difference {r['max_abs_diff']:.1e}")
    return 0


def cmd_bench_hap(args) -> int:
    from .bench.hap import bench_hap

    res = bench_hap(args.task, queries=args.queries, pairs=args.pairs)
    if args.json:
        print(json.dumps(res))
        return 0
    print(f"HAP roadmap {res['task']}: {res['poses']} poses, roadmap {res['roadmap_poses']} "
          f"(built in {res['build_time_s']} s{', cached' if res['from_cache'] else ''})")
    for kind, q in res["query"].items():
        ok = q["poses_per_s"] >= TARGETS["hap"]["min_query_poses_per_s"]
        print(f"constraint query ({kind}): {q['poses_per_s']:,.0f} poses/s on one core "
              f"({q['queries']} poses, {q['pass_fraction']:.1%} pass, tool checked against "
              f"{q['obstacles_checked']} boxes)  {'ok' if ok else 'MISSED'} (>={TARGETS['hap']['min_query_poses_per_s']:,})")
    c = res["smoothness"]
    print(f"straight task-space moves between nearby poses ({c['pairs']} pairs, {c['samples']} samples each):")
    print(f"  {'method':12s} {'path length rad (mean/median/max)':36s} {'largest joint jump rad (mean/median/max)'}")
    for k in ("hap", "free_ik", "nearest_ik"):
        L, J = c[k]["length_rad"], c[k]["max_jump_rad"]
        print(f"  {k:12s} {L['mean']:8.3f} {L['median']:8.3f} {L['max']:8.3f}            "
              f"{J['mean']:8.3f} {J['median']:8.3f} {J['max']:8.3f}")
    verdict = "smoother" if res["hap_smoother"] else "NOT smoother"
    print(f"HAP is {verdict} than free IK choice over the baseline poses")
    return 0


def _sb3_rows(speed: dict) -> list:
    if speed["stable_baselines3_updates_per_s"] is None:
        return [("stable-baselines3 SAC, updates/s", "not installed (pip install .[bench])")]
    ratio, want = speed["ratio_over_stable_baselines3"], TARGETS["pipeline"]["min_learner_over_sb3"]
    return [("stable-baselines3 SAC, same sizes, updates/s", f"{speed['stable_baselines3_updates_per_s']:.0f}"),
            ("  cbl / stable-baselines3, median of pairs" + ("" if ratio >= want else f"  MISSED (>= {want})"),
             f"{ratio:.2f}x")]


def cmd_bench_pipeline(args) -> int:
    from .bench.pipeline import bench_pipeline

    r = bench_pipeline(args.task, args.method, args.seconds, progress=not args.json)
    if args.json:
        print(json.dumps(r))
        return 0
    want = TARGETS["pipeline"]["min_actor_overhead_ratio"]
    ok = r["actor_overhead_ratio"] >= want
    lat = r["broadcast_latency_ms"]
    mem = r["peak_memory_mib"]
    print(f"pipeline, {r['method']} on {r['task']}, {r['seconds']:.0f} s steady-state windows")
    print(f"{'measure':44s} {'value':>12s}")
    for name, v in [
        ("bare environment, control steps/s", f"{r['bare_steps_per_s']:.0f}"),
        ("1 actor beside it (policy, publishing), steps/s", f"{r['actor_steps_per_s']:.0f}"),
        ("  actor / bare" + ("" if ok else f"  MISSED (>= {want})"), f"{r['actor_overhead_ratio']:.3f}"),
        ("1 actor alone, control steps/s", f"{r['one_actor']['steps_per_s']:.0f}"),
        ("1 actor alone, transitions/s", f"{r['one_actor']['transitions_per_s']:.1f}"),
        ("2 actors, control steps/s", f"{r['two_actors']['steps_per_s']:.0f}"),
        ("2 actors, transitions/s", f"{r['two_actors']['transitions_per_s']:.1f}"),
        ("  scaling 2 / 1 actors", f"{r['scaling_2_over_1']:.2f}x"),
        (f"learner updates/s, batch 256 ({r['learner_device']})", f"{r['learner_updates_per_s_batch256']:.0f}"),
        *_sb3_rows(r["learner_speed"]),
        ("weight broadcast latency to 2 actors, ms", " / ".join(f"{x:.2f}" for x in lat)),
        ("peak memory, learner process, MiB", f"{mem['learner_process']:.0f}"),
        ("peak memory, actors, MiB", " / ".join(f"{x:.0f}" for x in mem["actors"]))]:
        print(f"{name:44s} {v:>12s}")
    return 0
