"""`cbl bench ...`: the speed benchmarks (their targets are checked here, in cbl/bench/targets.py's
table, never in timed tests), wired to the CLI."""
from __future__ import annotations

import json

from cbl.bench.targets import TARGETS

from . import args as a


def add_parsers(sub) -> None:
    bench = sub.add_parser("bench", help="benchmarks (speed targets are checked here, not in tests)")
    bench_sub = bench.add_subparsers(dest="bench_command", metavar="BENCH", required=True,
                                     parser_class=a.Parser)
    bsim = bench_sub.add_parser("sim", help="control steps/s of each task vs ManiSkill's PushCube-v1")
    bsim.add_argument("--steps", type=a.positive_int, default=2000, help="timed steps per env and round")
    bsim.add_argument("--repeats", type=a.positive_int, default=3, help="interleaved rounds; best kept")
    bsim.add_argument("--json", action="store_true")
    bsim.set_defaults(func=cmd_bench_sim)
    bgmr = bench_sub.add_parser("gmr", help="GMR time for a 200-step trajectory and a single query")
    bgmr.add_argument("--task", type=a.task, default="CBL-CubePushSimple-v0")
    bgmr.add_argument("--json", action="store_true")
    bgmr.set_defaults(func=cmd_bench_gmr)
    bhap = bench_sub.add_parser("hap", help="constraint query speed and HAP vs free-IK smoothness")
    bhap.add_argument("--task", type=a.task, default="CBL-CubePushDifficult-v0")
    bhap.add_argument("--queries", type=a.positive_int, default=200_000, help="poses per timed query")
    bhap.add_argument("--pairs", type=a.positive_int, default=300, help="pose pairs for the comparison")
    bhap.add_argument("--json", action="store_true")
    bhap.set_defaults(func=cmd_bench_hap)
    bpipe = bench_sub.add_parser("pipeline", help="actor overhead, 1 vs 2 actors, learner updates/s, "
                                 "broadcast latency, peak memory")
    bpipe.add_argument("--task", type=a.task, default="CBL-CubePushSimple-v0")
    bpipe.add_argument("--method", type=a.method, default="sac-gmm-hap")
    bpipe.add_argument("--seconds", type=a.positive_float, default=15.0, help="steady-state window per phase")
    bpipe.add_argument("--json", action="store_true")
    bpipe.set_defaults(func=cmd_bench_pipeline)
    brob = bench_sub.add_parser("robot", help="the robot path's real-time figures through ur-rtde against cbl ursim "
                               "--model ur5 (125 Hz; the bridge refuses a UR5e at connect)")
    brob.add_argument("--seconds", type=a.positive_float, default=5.0, help="servoL window (default 5 s)")
    brob.add_argument("--trials", type=a.positive_int, default=5, help="stop and stale-marker trials (default 5)")
    brob.add_argument("--host", default="127.0.0.91", help="the loopback address the emulator binds (default 127.0.0.91)")
    brob.add_argument("--json", action="store_true")
    brob.set_defaults(func=cmd_bench_robot)
    bscale = bench_sub.add_parser(
        "scale", help="how many actors one learner serves: simulated actors (no simulator, the real wire and "
        "delivery code) against a real learner over Zenoh, directly and through a router",
        description="For each actor count: a fresh `cbl learner` on loopback, and that many simulated actors "
        "in a process of their own sending encoded transitions through the real spools and acks at --rate, "
        "subscribed to the weight broadcasts. Reports, over a window of --seconds after a 5 s warm-up: "
        "transitions stored against offered, SAC updates/s, ack size and cost, broadcast bytes and latency, the "
        "learner's, router's and load generator's CPU, the learner's memory, the largest spool and what was "
        "not stored; and the most actors the learner kept up with (stored >= 95%% of offered, nothing lost).")
    bscale.add_argument("--actors", type=a.actor_counts, default=[1, 8, 64, 256, 512],
                        help="comma-separated actor counts (default 1,8,64,256,512)")
    bscale.add_argument("--seconds", type=a.positive_float, default=20.0, help="measured window per count (default 20)")
    bscale.add_argument("--rate", type=a.positive_float, default=25.0,
                        help="transitions per second per actor (default 25, a SAC-GMM-HAP actor's)")
    bscale.add_argument("--via", type=a.scale_routes, default=["direct", "router"],
                        help="direct (peer to peer), router, or both comma-separated (default both)")
    bscale.add_argument("--per-session", type=a.positive_int, default=8,
                        help="simulated actors per Zenoh session, as actors per host (default 8)")
    bscale.add_argument("--task", type=a.task, default="CBL-CubePushSimple-v0")
    bscale.add_argument("--method", type=a.method, default="sac-gmm-hap")
    bscale.add_argument("--plot", metavar="PNG", help="also draw the curves (e.g. docs/img/scale.png)")
    bscale.add_argument("--json", action="store_true")
    bscale.set_defaults(func=cmd_bench_scale)


def cmd_bench_scale(args) -> int:
    from cbl.bench.scale import bench_scale, plot_scale, report_lines

    res = bench_scale(args.actors, args.seconds, args.rate, args.via, args.per_session, args.task, args.method,
                      progress=not args.json)
    if args.plot:
        plot_scale(res, args.plot)
    print(json.dumps(res) if args.json else "\n".join(report_lines(res)))
    return 0


def cmd_bench_sim(args) -> int:
    from cbl.bench.sim import bench_sim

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


def cmd_bench_robot(args) -> int:
    from cbl.bench.robot import bench_robot, report_lines

    r = bench_robot(args.seconds, args.trials, args.host, progress=not args.json)
    print(json.dumps(r) if args.json else "\n".join(report_lines(r)))
    return 0


def cmd_bench_gmr(args) -> int:
    from cbl.bench.gmr import bench_gmr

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
    from cbl.bench.hap import bench_hap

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
    from cbl.bench.pipeline import bench_pipeline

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
