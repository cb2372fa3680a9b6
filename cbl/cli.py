"""The `cbl` command line: argument parsing and wiring only; the work lives in the roles.

Every failure the user can cause (bad values, missing or corrupt files) ends with one line
on stderr and a non-zero exit, never a traceback (set CBL_DEBUG=1 to see one).
"""
from __future__ import annotations

import argparse
import os
import sys

from cbl_core.delivery import SPOOL_MESSAGES
from cbl_core.errors import CBLError
from cbl_core.names import METHODS, SETTINGS, TASK_IDS as TASKS
from cbl_core.wire import BROADCAST_EVERY, MAX_MESSAGE_BYTES

# The argument types; the role modules' parsers take them from here (`t._task`, ...).
from .arg_types import (_endpoint, _existing_file, _finite_float, _float_list, _int_at_least,  # noqa: F401
                        _key_part, _message_mb, _method, _nonneg_int, _positive_float, _positive_int, _seed, _task)
from .aruco_commands import add_aruco_parsers
from .bridge_command import add_bridge_parser
from .chaos_command import add_chaos_parser
from .experiment_commands import add_experiment_parsers
from .ursim.cli import add_ursim_parser
from .roles import cmd_actors, cmd_learner, cmd_router, cmd_status
from .commands import (cmd_bench_gmr, cmd_bench_robot, cmd_bench_hap, cmd_bench_pipeline, cmd_bench_sim, cmd_demos,
                       cmd_eval, cmd_refine, cmd_render, cmd_replay, cmd_train, cmd_ur5_fk, cmd_ur5_ik, cmd_ur5_urdf)
from .hap_commands import (cmd_hap_audit, cmd_hap_build, cmd_hap_coverage, cmd_hap_info, cmd_hap_plot,
                           cmd_hap_probe)



LISTEN_HELP = "Zenoh endpoint the learner listens on (default tcp/127.0.0.1:7447; tcp/0.0.0.0:7447 for other hosts)"
ZENOH_CONFIG_HELP = "a Zenoh JSON5 config file (deploy/zenoh/*.json5); the endpoint options override it"


def _add_joiner(p) -> None:
    """What a process joining a live run needs: cbl actors, cbl status."""
    p.add_argument("--connect", type=_endpoint, default=None, metavar="ENDPOINT",
                   help="the learner's or a router's endpoint (required unless --zenoh-config gives one)")
    p.add_argument("--run", type=_key_part, default=None, help="run id (default: the only live run)")
    p.add_argument("--run-dir", default=None,
                   help="a run directory of this host: its endpoint.json gives --connect and --run")
    p.add_argument("--zenoh-config", type=_existing_file, default=None, help=ZENOH_CONFIG_HELP)
    p.add_argument("--json", action="store_true")


def _add_budgets(p) -> None:
    p.add_argument("--budget-episodes", type=_positive_int, default=None, help="stop after this many episodes")
    p.add_argument("--budget-updates", type=_positive_int, default=None, help="stop after this many SAC updates")
    p.add_argument("--budget-seconds", type=_positive_float, default=None, help="stop after this many seconds")
    p.add_argument("--broadcast-every", type=_positive_int, default=BROADCAST_EVERY,
                   help=f"SAC updates between weight broadcasts (default {BROADCAST_EVERY}; fewer: less policy lag)")
    p.add_argument("--eval-episodes", type=_nonneg_int, default=20,
                   help="evaluation ICs at the end (default 20; 0 skips it, e.g. on a host without Vulkan)")




def _add_bounds(p, replay: bool = True, spool: bool = True) -> None:
    """The run's resource bounds (docs/reliability.md, "Bounds")."""
    if replay:
        p.add_argument("--replay-capacity", type=_positive_int, default=None, metavar="N",
                       help="transitions the replay holds, the oldest overwritten past it (default: the method's, 100000)")
    if spool:
        p.add_argument("--spool-messages", type=_positive_int, default=SPOOL_MESSAGES, metavar="N", help=(
            f"unacknowledged messages each actor keeps, the oldest dropped and counted past it (default {SPOOL_MESSAGES})"))
    p.add_argument("--max-message-mb", type=_message_mb, default=None, metavar="MB",
                   help=f"larger incoming messages are counted and dropped (default {MAX_MESSAGE_BYTES / 2**20:g}, at least 4)")


# ----------------------------------------------------------------------------- parser
class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (the usage is in --help)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _add_settings(p) -> None:
    p.add_argument("--settings", choices=SETTINGS, default=None,
                   help="project (default): this project's exploration, its tool check in both constraints, "
                   "constrained evaluation | paper: exploration as wide as the paper's (15 cm, 0.8 rad, no "
                   "action cost or mean pull), the paper's constraint in training only (docs/results.md)")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="cbl", description="Constrained Bootstrapped Learning: few-shot UR5 skill adaptation "
        "(GMM skill models refined by SAC, HAP-constrained exploration, Zenoh actor-learner).")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True, parser_class=_Parser)

    ur5 = sub.add_parser("ur5", help="UR5 closed-form kinematics and model",
                         description="UR5 kinematics in the UR controller's base frame, tool flange "
                         "(tool0), metres and axis-angle radians.")
    ur5_sub = ur5.add_subparsers(dest="ur5_command", metavar="SUBCOMMAND", required=True,
                                 parser_class=_Parser)
    fk = ur5_sub.add_parser("fk", help="forward kinematics: joint angles -> tool0 pose")
    fk.add_argument("--q", nargs=6, type=_finite_float, required=True, metavar="Q",
                    help="six joint angles in radians (shoulder pan .. wrist 3)")
    fk.add_argument("--json", action="store_true", help='print {"pose": [x, y, z, rx, ry, rz]}')
    fk.set_defaults(func=cmd_ur5_fk)
    ik = ur5_sub.add_parser("ik", help="inverse kinematics: tool0 pose -> up to 8 solutions")
    ik.add_argument("--pose", nargs=6, type=_finite_float, required=True,
                    metavar=("X", "Y", "Z", "RX", "RY", "RZ"), help="tool0 pose: metres and axis-angle")
    ik.add_argument("--json", action="store_true",
                    help='print {"solutions": [[q1..q6], ...]} (only those inside the joint limits)')
    ik.set_defaults(func=cmd_ur5_ik)
    urdf = ur5_sub.add_parser("urdf", help="write the generated UR5 + pusher URDF")
    urdf.add_argument("--out", required=True, help="output .urdf path")
    urdf.set_defaults(func=cmd_ur5_urdf)

    demos = sub.add_parser("demos", help="record scripted demonstrations (ManiSkill trajectory format)",
                           description="Run the scripted demonstrator on ICs seed, seed+1, ... until --num "
                           "succeed; failures and collisions are counted, not saved. Writes "
                           "OUT/trajectory.h5 and OUT/trajectory.json.")
    demos.add_argument("--task", type=_task, required=True, help=" | ".join(TASKS))
    demos.add_argument("--num", type=_positive_int, default=30, help="demonstrations to save (default 30)")
    demos.add_argument("--seed", type=_seed, default=0, help="first IC seed (default 0)")
    demos.add_argument("--out", required=True, help="output directory")
    demos.add_argument("--json", action="store_true", help="print the summary as JSON")
    demos.set_defaults(func=cmd_demos)

    render = sub.add_parser("render", help="render a task's initial scene to a PNG (CPU via lavapipe)")
    render.add_argument("--task", type=_task, required=True, help=" | ".join(TASKS))
    render.add_argument("--seed", type=_seed, default=0, help="IC seed (default 0)")
    render.add_argument("--out", required=True, help="output .png")
    render.add_argument("--json", action="store_true")
    render.set_defaults(func=cmd_render)

    replay = sub.add_parser("replay", help="replay a recorded demonstration into a GIF or MP4")
    replay.add_argument("--traj", required=True, help="trajectory .h5 (or its directory)")
    replay.add_argument("--episode", type=int, default=0, help="episode id (default 0)")
    replay.add_argument("--out", required=True, help="output .gif or .mp4")
    replay.add_argument("--every", type=_positive_int, default=2, help="render every N control steps")
    replay.add_argument("--json", action="store_true")
    replay.set_defaults(func=cmd_replay)

    tr = sub.add_parser("train", help="train a refinement policy (Table I methods)",
                        description="Train METHOD on TASK. Writes RUN_DIR/metrics.csv, RUN_DIR/policy.pt "
                        "(policy, skill model, configuration), RUN_DIR/learning_curve.png.")
    tr.add_argument("--local", action="store_true", help="single process (no Zenoh); uses --episodes")
    tr.add_argument("--resume", metavar="RUN_DIR", default=None,
                    help="continue a distributed run from RUN_DIR/policy.pt (task and method from it)")
    tr.add_argument("--actors", type=_positive_int, default=None,
                    help="actor processes (default: the cores left after the learner, at least 1)")
    _add_budgets(tr)
    _add_bounds(tr)
    tr.add_argument("--listen", type=_endpoint, default=None, help=LISTEN_HELP + "; where the default is taken, "
                    "a free port on 127.0.0.1, written to RUN_DIR/endpoint.json")
    tr.add_argument("--task", type=_task, default=None, help=" | ".join(TASKS) + " (required unless --resume)")
    tr.add_argument("--method", type=_method, default=None, help=" | ".join(METHODS) + " (required unless --resume)")
    tr.add_argument("--episodes", type=_positive_int, default=1000, help="training episodes (default 1000)")
    tr.add_argument("--seed", type=_seed, default=0)
    _add_settings(tr)
    tr.add_argument("--run-dir", default=None, help="output directory (required unless --resume)")
    tr.add_argument("--json", action="store_true")
    tr.set_defaults(func=cmd_train)
    ev = sub.add_parser("eval", help="evaluate a method on ICs derived from --seed",
                        description="Prints task, method, episodes, success_rate, collision_rate, "
                        "violation_rate, mean_return. Evaluation ICs never overlap training ones.")
    ev.add_argument("--task", type=_task, required=True, help=" | ".join(TASKS))
    ev.add_argument("--method", type=_method, required=True, help=" | ".join(METHODS))
    ev.add_argument("--checkpoint", default=None, help="policy.pt from cbl train (not needed for gmm)")
    ev.add_argument("--episodes", type=_positive_int, default=20)
    ev.add_argument("--seed", type=_seed, default=0)
    ev.add_argument("--json", action="store_true")
    ev.set_defaults(func=cmd_eval)
    rf = sub.add_parser("refine", help="few-shot refinement of a policy on one IC (paper section IV-C)",
                        description="Refines the checkpoint's policy on the IC of --ic-seed for --episodes "
                        "refinement episodes (each: a few stochastic rollouts in simulation, SAC updates, then "
                        "one deterministic execution whose success is reported). Prints task, ic_seed, "
                        "episodes, success_by_episode, first_success (1-based, or null) and seconds. "
                        "Without --checkpoint it starts from an untrained policy: the GMM.")
    rf.add_argument("--task", type=_task, required=True, help=" | ".join(TASKS))
    rf.add_argument("--checkpoint", default=None, help="policy.pt of a sac-gmm method (default: none, the GMM)")
    rf.add_argument("--method", type=_method, default="sac-gmm-hap",
                    help="the method to refine without --checkpoint (default sac-gmm-hap)")
    rf.add_argument("--ic-seed", type=_seed, required=True, help="the IC to adapt to (as env.reset(seed=...))")
    rf.add_argument("--episodes", type=_positive_int, default=5, help="refinement episodes (default 5)")
    rf.add_argument("--seed", type=_seed, default=0, help="seed of the refinement's own randomness")
    rf.add_argument("--json", action="store_true")
    rf.set_defaults(func=cmd_refine)
    add_experiment_parsers(sub, sys.modules[__name__])
    add_aruco_parsers(sub, sys.modules[__name__])
    add_bridge_parser(sub, sys.modules[__name__])
    add_chaos_parser(sub, sys.modules[__name__])
    add_ursim_parser(sub, sys.modules[__name__])

    ln = sub.add_parser("learner", help="the learner role alone (actors join it from other hosts)",
                        description="Serve a run: SAC updates on what the actors publish, weights "
                        "broadcast, metrics.csv and checkpoints in RUN_DIR, stop at a budget, evaluate.")
    ln.add_argument("--task", type=_task, default=None, help=" | ".join(TASKS) + " (required unless --resume)")
    ln.add_argument("--method", type=_method, default=None, help=" | ".join(METHODS) + " (required unless --resume)")
    ln.add_argument("--run-dir", default=None, help="output directory (required unless --resume)")
    ln.add_argument("--resume", metavar="RUN_DIR", default=None, help="continue the run in RUN_DIR/policy.pt")
    _add_budgets(ln)
    _add_bounds(ln, spool=False)
    ln.add_argument("--listen", type=_endpoint, default=None, help=LISTEN_HELP)
    ln.add_argument("--connect", type=_endpoint, default=None, help="also connect to a router (cbl router)")
    ln.add_argument("--run", type=_key_part, default=None, help="run id in the key expressions (default: RUN_DIR's name)")
    ln.add_argument("--seed", type=_seed, default=0)
    _add_settings(ln)
    ln.add_argument("--zenoh-config", type=_existing_file, default=None, help=ZENOH_CONFIG_HELP)
    ln.add_argument("--json", action="store_true")
    ln.set_defaults(func=cmd_learner)
    ac = sub.add_parser("actors", help="N supervised actor processes joining a learner",
                        description="Ask the learner at ENDPOINT for the run's configuration, start N "
                        "actor processes and restart any that exits or loses its liveliness token. "
                        "Stops when the learner stops the run, or on Ctrl-C.")
    _add_joiner(ac)
    ac.add_argument("--num", type=_positive_int, default=max(1, os.cpu_count() or 1),
                    help="actor processes (default: one per core)")
    ac.add_argument("--seed", type=_seed, default=None, help="seed of the IC streams (default from the pid)")
    ac.add_argument("--id-prefix", type=_key_part, default=None, help="actor id prefix (default HOST-PID-actor)")
    _add_bounds(ac, replay=False)
    ac.add_argument("--wait", type=_positive_float, default=120.0, help="seconds to wait for the learner")
    ac.add_argument("--out", default=None, help="write actors.json (actor id -> pid) and each actor's delivery "
                    "record (deliveries/<id>.json: messages sent, and what the learner acked) here")
    ac.set_defaults(func=cmd_actors)
    ro = sub.add_parser("router", help="a Zenoh router (Python session in router mode) for many hosts",
                        description="Learner and actors on several hosts can all connect to one router "
                        "instead of to each other.")
    ro.add_argument("--listen", type=_endpoint, default=None, help="default tcp/0.0.0.0:7447 (or the config file's)")
    ro.add_argument("--seconds", type=_positive_float, default=None, help="stop after this long (default: never)")
    ro.add_argument("--zenoh-config", type=_existing_file, default=None, help=ZENOH_CONFIG_HELP)
    ro.set_defaults(func=cmd_router)
    st = sub.add_parser("status", help="a live run: actors, learner version, transitions, lag",
                        description="Live actors (from liveliness), learner version, transitions "
                        "received, rejected messages and policy lag of the run at ENDPOINT.")
    _add_joiner(st)
    st.add_argument("--timeout", type=_positive_float, default=3.0, help="seconds to wait for answers")
    st.set_defaults(func=cmd_status)

    hap = sub.add_parser("hap", help="HAP roadmaps: build, inspect, plot, check coverage",
                         description="The Hausdorff approximation planner's task-space subspaces; the "
                         "largest one is the roadmap that constrains exploration.")
    hap_sub = hap.add_subparsers(dest="hap_command", metavar="SUBCOMMAND", required=True,
                                 parser_class=_Parser)
    hb = hap_sub.add_parser("build", help="build (or take from the cache) a task's roadmap")
    hb.add_argument("--task", type=_task, required=True, help=" | ".join(TASKS))
    hb.add_argument("--out", required=True, help="output .npz")
    hb.add_argument("--resolution", type=_finite_float, default=None, help="grid spacing in m (task default 0.04)")
    hb.add_argument("--epsilon", type=_finite_float, default=1.0, help="max L-inf joint change between neighbours (rad)")
    hb.add_argument("--radius", type=_finite_float, default=None, help="neighbour radius in the pose metric (m; default 1.5 x resolution)")
    hb.add_argument("--threshold", type=_finite_float, default=None, help="constraint distance (m; default = resolution)")
    hb.add_argument("--roots", type=_positive_int, default=3, help="random roots per subspace")
    hb.add_argument("--max-subspaces", type=_positive_int, default=5)
    hb.add_argument("--seed", type=_seed, default=0)
    hb.add_argument("--force", action="store_true", help="rebuild even if the cache holds it")
    hb.add_argument("--json", action="store_true")
    hb.set_defaults(func=cmd_hap_build)
    hi = hap_sub.add_parser("info", help="poses, subspaces, coverage, parameters of a roadmap")
    hi.add_argument("roadmap", help="roadmap .npz")
    hi.add_argument("--json", action="store_true")
    hi.set_defaults(func=cmd_hap_info)
    hp = hap_sub.add_parser("plot", help="3D picture of a roadmap coloured by subspace, with obstacles")
    hp.add_argument("roadmap", help="roadmap .npz")
    hp.add_argument("--out", required=True, help="output .png")
    hp.set_defaults(func=cmd_hap_plot)
    hc = hap_sub.add_parser("coverage", help="fraction of demonstration poses on the roadmap")
    hc.add_argument("--roadmap", required=True)
    hc.add_argument("--demos", required=True, help="trajectory .h5 or its directory")
    hc.add_argument("--json", action="store_true")
    hc.set_defaults(func=cmd_hap_coverage)
    ha = hap_sub.add_parser(
        "audit", help="does each constraint flag the batches that collide, and only those?",
        description="Runs refinement episodes with no constraint (every batch executes) under two "
        "explorations, uniform random delta theta and the learner's initial policy, and scores what "
        "the baseline and HAP constraints would have said before each batch: recall (colliding "
        "batches flagged), false_alarm (batches of successful episodes flagged), demo_flagged, "
        "base_flagged (the GMM's own trajectory) and allowed_poses.")
    ha.add_argument("--task", type=_task, required=True, help=" | ".join(TASKS))
    ha.add_argument("--episodes", type=_positive_int, default=50, help="episodes per exploration (default 50)")
    ha.add_argument("--seed", type=_seed, default=0, help="IC and exploration seed (default 0)")
    ha.add_argument("--roadmap", default=None, help="a roadmap .npz of the task (default: the cached one, built if needed)")
    ha.add_argument("--out", default=None, help="also write the audit with every batch's record to this .json")
    ha.add_argument("--settings", choices=SETTINGS, default="project",
                    help="the delta-theta scale the explorations act in: project (default) or paper (15 cm, 0.8 rad)")
    ha.add_argument("--json", action="store_true")
    ha.set_defaults(func=cmd_hap_audit)
    hq = hap_sub.add_parser(
        "probe", help="would an added obstacle give HAP something to do? (seconds, no roadmap, no simulator)",
        description="Tracks the skill's poses under uniform delta theta exploration with the analytic UR5 "
        "model, in the task's HAP scene plus the boxes given, and counts the batches the exact-pose baseline "
        "admits whose tracked arm collides or jumps (the audit's checks 2 and 3, estimated), with the "
        "clearance of the demonstrations and of the GMM from each obstacle. See actors/scene_probe.py.")
    hq.add_argument("--task", type=_task, required=True, help=" | ".join(TASKS))
    hq.add_argument("--add-box", action="append", metavar="CX,CY,CZ,HX,HY,HZ",
                    help="an obstacle box added to the scene: centre and half sizes in m, UR base frame (repeatable; "
                         "write --add-box=-0.1,... for a value that starts with a minus)")
    hq.add_argument("--episodes", type=_positive_int, default=150, help="explored episodes (default 150)")
    hq.add_argument("--seed", type=_seed, default=0, help="exploration seed (default 0)")
    hq.add_argument("--settings", choices=SETTINGS, default="paper",
                    help="the delta-theta scale explored: paper (default, 15 cm, 0.8 rad) or project")
    hq.add_argument("--json", action="store_true")
    hq.set_defaults(func=cmd_hap_probe)

    bench = sub.add_parser("bench", help="benchmarks (speed targets are checked here, not in tests)")
    bench_sub = bench.add_subparsers(dest="bench_command", metavar="BENCH", required=True,
                                     parser_class=_Parser)
    bsim = bench_sub.add_parser("sim", help="control steps/s of each task vs ManiSkill's PushCube-v1")
    bsim.add_argument("--steps", type=_positive_int, default=2000, help="timed steps per env and round")
    bsim.add_argument("--repeats", type=_positive_int, default=3, help="interleaved rounds; best kept")
    bsim.add_argument("--json", action="store_true")
    bsim.set_defaults(func=cmd_bench_sim)
    bgmr = bench_sub.add_parser("gmr", help="GMR time for a 200-step trajectory and a single query")
    bgmr.add_argument("--task", type=_task, default="CBL-CubePushSimple-v0")
    bgmr.add_argument("--json", action="store_true")
    bgmr.set_defaults(func=cmd_bench_gmr)
    bhap = bench_sub.add_parser("hap", help="constraint query speed and HAP vs free-IK smoothness")
    bhap.add_argument("--task", type=_task, default="CBL-CubePushDifficult-v0")
    bhap.add_argument("--queries", type=_positive_int, default=200_000, help="poses per timed query")
    bhap.add_argument("--pairs", type=_positive_int, default=300, help="pose pairs for the comparison")
    bhap.add_argument("--json", action="store_true")
    bhap.set_defaults(func=cmd_bench_hap)
    bpipe = bench_sub.add_parser("pipeline", help="actor overhead, 1 vs 2 actors, learner updates/s, "
                                 "broadcast latency, peak memory")
    bpipe.add_argument("--task", type=_task, default="CBL-CubePushSimple-v0")
    bpipe.add_argument("--method", type=_method, default="sac-gmm-hap")
    bpipe.add_argument("--seconds", type=_positive_float, default=15.0, help="steady-state window per phase")
    bpipe.add_argument("--json", action="store_true")
    bpipe.set_defaults(func=cmd_bench_pipeline)
    brob = bench_sub.add_parser("robot", help="the robot path's real-time figures through ur-rtde against cbl ursim "
                               "--model ur5 (125 Hz; the bridge refuses a UR5e at connect)")
    brob.add_argument("--seconds", type=_positive_float, default=5.0, help="servoL window (default 5 s)")
    brob.add_argument("--trials", type=_positive_int, default=5, help="stop and stale-marker trials (default 5)")
    brob.add_argument("--host", default="127.0.0.91", help="the loopback address the emulator binds (default 127.0.0.91)")
    brob.add_argument("--json", action="store_true")
    brob.set_defaults(func=cmd_bench_robot)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "bench":
        # One thread per process, as in an actor: OpenMP threads of several processes fight over 2 cores.
        os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        return args.func(args)
    except CBLError as e:
        print(f"cbl: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("cbl: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - the promise is one line, never a traceback
        if os.environ.get("CBL_DEBUG"):
            raise
        print(f"cbl: error: {e.__class__.__name__}: {e} (set CBL_DEBUG=1 for a traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
