"""`cbl bridge`: the hardware bridge's episodes (bridge/session.py), wired to a robot, a
camera, a policy and a run directory. `--robot twin --camera twin` runs it all on the twin
(bridge/twin.py): a second SAPIEN scene with the discrepancies of --discrepancy."""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from cbl_core.atomic import atomic_write_text
from cbl_core.errors import CBLError

from .commands import _print

METHODS = ("gmm", "sac-gmm", "sac-gmm-baseline-poses", "sac-gmm-hap")
IC_STREAM = 77  # the bridge's own IC stream on the twin (eval_ic_seed(77, i)): no run trains on it


def add_bridge_parser(sub, t) -> None:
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
    br.add_argument("--task", type=t._task, required=True, help="CBL-DrawerPull-v0 | CBL-CubePushSimple-v0 | CBL-CubePushDifficult-v0 (their marker "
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
    br.add_argument("--zenoh-config", type=t._existing_file, default=None,
                    help="the Zenoh profile for --connect, e.g. DIR/zenoh/bridge.json5 of a secured run (cbl certs)")
    br.add_argument("--method", default="sac-gmm-hap", choices=METHODS,
                    help="gmm: the skill alone; else the refining method (default sac-gmm-hap)")
    br.add_argument("--episodes", type=t._positive_int, default=10, help="episodes (default 10)")
    br.add_argument("--refine-episodes", type=t._nonneg_int, default=5,
                    help="few-shot refinement episodes in the mirror per episode (default 5; 0: zero-shot)")
    br.add_argument("--discrepancy", default="table2", choices=("table2", "none"),
                    help="the twin's discrepancies: table2 (base 1.1 cm and cube 1 cm off, pixel noise, "
                    "friction 0.7x, mass 1.3x, one period of latency; on the drawer the cabinet is 1 cm off and "
                    "the drawer takes the cube's friction and mass; the default) or none")
    br.add_argument("--seed", type=t._seed, default=IC_STREAM, help=f"the twin's IC stream (default {IC_STREAM})")
    br.add_argument("--run-dir", default=None, help="where the run log and report go (default runs/bridge-<time>)")
    t._add_bounds(br, replay=False)  # of its link to a live run (--connect)
    br.add_argument("--json", action="store_true", help="print the report as JSON")
    br.set_defaults(func=cmd_bridge)


def _policy_file(task: str, method: str, checkpoint, connect=None) -> Path | None:
    if method == "gmm" or connect:
        return None
    if checkpoint is not None:
        return Path(checkpoint)
    path = Path(__file__).resolve().parent.parent / "results" / "policies" / f"{task}-{method}.pt"
    if not path.is_file():
        raise CBLError(f"no committed policy for {method} on {task}: give --checkpoint")
    return path


def _totals(episodes: list) -> dict:
    n = len(episodes)

    def rate(key):
        known = [e[key] for e in episodes if e.get(key) is not None]
        return sum(map(bool, known)) / len(known) if known else (None if n else 0.0)

    per_batch = [e["refinement_seconds_per_batch"] for e in episodes if e["refinement_seconds_per_batch"] is not None]
    roles = sorted({r for e in episodes for r in e["perception_error"]})
    mirror_s = sum(e["mirror_s"] for e in episodes)
    import numpy as np

    def med(role, key):
        v = [e["perception_error"][role][key] for e in episodes
             if role in e["perception_error"] and e["perception_error"][role][key] is not None]
        return round(float(np.median(v)), 2) if v else None

    return {"episodes": n, "success_rate": rate("success"), "collision_rate": rate("collision"),
            "refusals": sum(e["refusals"] for e in episodes),
            "watchdog_stops": sum(e["watchdog_stops"] for e in episodes),
            "protective_stops": sum(e["protective_stops"] for e in episodes),
            "robot_holds": sum(e.get("robot_holds", 0) for e in episodes),
            "max_step_mm": max((e["max_step_mm"] for e in episodes), default=0.0),
            "timing_ratio": (round(sum(e["executed_s"] for e in episodes) / mirror_s, 4) if mirror_s else None),
            "servo_false": sum(e["servo_false"] for e in episodes),
            "perception_error": {r: {k: med(r, k) for k in ("median_mm", "median_xy_mm", "median_deg")} for r in roles},
            "refinement_seconds_per_batch": round(float(np.mean(per_batch)), 2) if per_batch else None}


def _write_report(run_dir: Path, results: list, task, method, robot, camera, policy, refine_episodes,
                  **extra) -> dict:
    """The run's report (its episodes and their totals), written to RUN_DIR/report.json."""
    report = {"task": task, "method": method, "robot": robot, "camera": camera,
              "checkpoint": None if policy is None else str(policy), "refine_episodes": refine_episodes,
              **extra, "episodes": results, "total": _totals(results), "run_log": str(run_dir / "run.jsonl")}
    atomic_write_text(run_dir / "report.json", json.dumps(report, indent=2))
    return report


def run_bridge(task: str, robot: str, camera: str, method: str = "sac-gmm-hap", checkpoint=None,
               episodes: int = 10, refine_episodes: int = 5, discrepancy: str = "table2", seed: int = IC_STREAM,
               intrinsics=None, markers=None, run_dir=None, progress: bool = True, connect=None,
               zenoh_config=None, link_bounds: dict | None = None) -> dict:
    """The bridge's run: its report (per episode and in total), also written to RUN_DIR/report.json.
    `connect`: a live run's Zenoh endpoint; the refinement starts from its learner's newest
    agent and publishes its rollouts there (bridge/learner_link.py); `zenoh_config`: the Zenoh
    profile of that link (a secured run's bridge profile); `link_bounds` its spool's and
    message size's (LearnerLink's `spool_messages`, `max_message_bytes`)."""
    from actors.envs import check_task
    from bridge.scenes import scene_for

    check_task(task)
    scene_for(task)
    twin_robot, twin_camera = robot == "twin", camera == "twin"
    if twin_robot != twin_camera:
        raise CBLError("--robot twin and --camera twin go together: the twin's camera sees the twin's scene")
    if camera == "ursim" and not robot.startswith("ur-rtde://"):
        raise CBLError("--camera ursim goes with --robot ur-rtde://HOST, the host where `cbl ursim` runs")
    if connect and method == "gmm":
        raise CBLError("--connect gives a policy to refine; the gmm method has none")
    policy = _policy_file(task, method, checkpoint, connect)
    run_dir = Path(run_dir or f"runs/bridge-{time.strftime('%Y%m%d-%H%M%S')}")
    run_dir.mkdir(parents=True, exist_ok=True)
    link = None
    if connect:
        from bridge.learner_link import LearnerLink
        link = LearnerLink(connect, task, method, zenoh_config=zenoh_config, **(link_bounds or {}))
    try:
        if not twin_robot:
            return _run_hardware(task, robot, camera, method, policy, episodes, refine_episodes, intrinsics,
                                 markers, run_dir, link, seed=seed)
        return _run_twin(task, method, policy, episodes, refine_episodes, discrepancy, seed, intrinsics, markers,
                         run_dir, progress, link)
    finally:
        if link is not None:
            link.close()


def _source(policy, link) -> dict:
    if link is None:
        return {}
    return {"connect": {"run": link.run, "bridge_id": link.bridge_id, "agent_version": link.version,
                        "agents_received": link.agents_received, "transitions_published": link.sent}}


def _run_twin(task, method, policy, episodes, refine_episodes, discrepancy, seed, intrinsics, markers, run_dir,
              progress, link) -> dict:
    from actors.envs import eval_ic_seed
    from bridge.few_shot import FewShotConfig
    from bridge.mirror import SimMirror
    from bridge.perception import ScenePerception
    from bridge.safety import SafetyLimits, SafetyMonitor
    from bridge.session import BridgeConfig, BridgeSession
    from bridge.aruco_files import load_intrinsics, load_markers
    from bridge.twin import TABLE_II, TwinDiscrepancy, TwinRobot, TwinWorld
    from tqdm import tqdm

    world = TwinWorld(task, TABLE_II if discrepancy == "table2" else TwinDiscrepancy(), seed=seed)
    cam = world.camera()
    markers_file = Path(markers) if markers else run_dir / "M.yaml"
    if markers is None:
        import yaml
        atomic_write_text(markers_file, yaml.safe_dump(world.marker_spec()))
    marker_set = load_markers(markers_file)
    K, dist = (load_intrinsics(intrinsics) if intrinsics else (cam.K, cam.dist))
    perception = ScenePerception(marker_set, K, dist, world.mounts)
    mirror = SimMirror(task, policy, method, FewShotConfig(), link=link)
    results = []
    with TwinRobot(world) as bot:
        controller = dict(bot.controller)
        monitor = SafetyMonitor(SafetyLimits(), bot, run_dir / "run.jsonl", clock=lambda: world.time)
        session = BridgeSession(bot, cam, perception, mirror, monitor, world=world,
                                config=BridgeConfig(refine_episodes=refine_episodes))
        try:
            for i in tqdm(range(episodes), desc=f"bridge {method} {task}", disable=not progress):
                results.append(session.episode(eval_ic_seed(seed, i)))
        finally:
            monitor.close()
            mirror.close()
            world.close()
    return _write_report(run_dir, results, task=task, method=method, robot="twin", camera="twin", policy=policy,
                         refine_episodes=refine_episodes, controller=controller, discrepancy=world.discrepancy.to_dict(),
                         ic_seeds=[r["ic_seed"] for r in results], **_source(policy, link))


# s: the marker age allowed with `--camera ursim`. The emulator renders on the CPU (lavapipe,
# about 10 pictures/s at 1280x720, each 60 to 100 ms old when it arrives), slower than the
# 30 fps camera the default 0.2 s is set for; the run log records the override.
URSIM_MARKER_MAX_AGE = 0.3


def _limits(camera: str):
    from bridge.safety import SafetyLimits

    if camera == "ursim":
        return SafetyLimits(marker_max_age=URSIM_MARKER_MAX_AGE, overrides=("marker_max_age",))
    return SafetyLimits()


def _run_hardware(task, robot, camera, method, policy, episodes, refine_episodes, intrinsics, markers,
                  run_dir, link=None, seed: int = IC_STREAM) -> dict:
    """A UR5 over ur-rtde (or `cbl ursim`) in wall-clock time, and a real camera (or the
    emulator's). A person puts the scene back between episodes (Enter) and success is not
    known to the bridge (None); with `--camera ursim` the emulator's scene does both."""
    import signal

    from actors.envs import eval_ic_seed
    from bridge.aruco_files import load_intrinsics, load_markers
    from bridge.camera import OpenCVCamera, StreamCamera
    from bridge.few_shot import FewShotConfig
    from bridge.mirror import SimMirror
    from bridge.perception import ScenePerception
    from bridge.rtde_backend import RTDEBackend
    from bridge.operator_key import OperatorKey
    from bridge.safety import SafetyLimits, SafetyMonitor
    from bridge.scene_operator import PersonAtTheCell, UrsimScene
    from bridge.scenes import scene_for
    from bridge.session import SKILL_PERIOD, BridgeConfig, BridgeSession
    from cbl_core.realtime import freeze_heap

    host = robot[len("ur-rtde://"):] if robot.startswith("ur-rtde://") else ""
    if not host:
        raise CBLError(f"--robot must be ur-rtde://HOST or twin, got {robot!r}")
    if camera == "ursim":
        cam = StreamCamera(host)
        K, dist = cam.K, cam.dist
        markers_file = Path(markers) if markers else run_dir / "M.yaml"
        if markers is None:
            import yaml
            atomic_write_text(markers_file, yaml.safe_dump(cam.marker_spec))
        marker_set = load_markers(markers_file)
    else:
        try:
            index = int(camera)
        except ValueError:
            raise CBLError(f"--camera must be a camera index, twin or ursim, got {camera!r}") from None
        if intrinsics is None or markers is None:
            raise CBLError("a real camera needs --intrinsics K.yaml and --markers M.yaml")
        K, dist, size = load_intrinsics(intrinsics, with_size=True)
        marker_set = load_markers(markers)
        cam = OpenCVCamera(index, K, dist, size)
    perception = ScenePerception(marker_set, K, dist, scene_for(task).mounts)
    scene = UrsimScene(host) if camera == "ursim" else PersonAtTheCell(episodes)
    mirror = SimMirror(task, policy, method, FewShotConfig(), link=link)
    results, controller, stats = [], None, {}
    key = None
    previous = {}

    def stop_on_signal(signum, frame):  # SIGTERM or SIGINT: servoStop, then stopScript, then exit
        bot.close()
        raise SystemExit(128 + signum)
    freeze_heap()
    try:
        with RTDEBackend(host, waypoint_period=SKILL_PERIOD) as bot:
            for sig in (signal.SIGTERM, signal.SIGINT):
                previous[sig] = signal.signal(sig, stop_on_signal)
            controller = dict(bot.controller)
            monitor = SafetyMonitor(_limits(camera), bot, run_dir / "run.jsonl")
            monitor.start_watchdog()
            key = OperatorKey(monitor)
            key.start()
            session = BridgeSession(bot, cam, perception, mirror, monitor, scene=scene,
                                    config=BridgeConfig(refine_episodes=refine_episodes))
            try:
                for i in range(episodes):
                    results.append(session.episode(eval_ic_seed(seed, i) if camera == "ursim" else i))
            finally:
                key.stop()
                monitor.close()
                stats = bot.stats()
                stats["step_limit_mm"] = round(1000.0 * bot.speed * bot.period, 3)
                stats["overruns"] = session.pacer.overruns
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        cam.close()
        scene.close()
        mirror.close()
    return _write_report(run_dir, results, task=task, method=method, robot=robot, camera=camera, policy=policy,
                         refine_episodes=refine_episodes, controller=controller, robot_stats=stats,
                         ic_seeds=[r["ic_seed"] for r in results], **_source(policy, link))


def cmd_bridge(args) -> int:
    report = run_bridge(args.task, args.robot, args.camera, args.method, args.checkpoint, args.episodes,
                        args.refine_episodes, args.discrepancy, args.seed, args.intrinsics, args.markers,
                        args.run_dir, progress=not args.json and sys.stderr.isatty(), connect=args.connect,
                        zenoh_config=args.zenoh_config, link_bounds={
                            "spool_messages": args.spool_messages, "max_message_bytes": args.max_message_mb})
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
    _print(report, args.json, "\n".join(lines))
    return 0
