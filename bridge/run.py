"""The bridge's run, written once for the twin and the robot: open a cell, run episodes of
`BridgeSession` in it, write RUN_DIR/report.json.

A cell is what the session runs against:
- the twin (`--robot twin --camera twin`): a second SAPIEN scene with the discrepancies of
  --discrepancy (bridge/twin.py), its rendered camera, lock step, the twin's clock;
- a UR over ur-rtde (a UR5, or `cbl ursim`) in wall-clock time, with a real camera (K.yaml
  and M.yaml given) or the emulator's (`--camera ursim`, whose scene also puts itself back);
  the controller's watchdog, the operator key, and SIGTERM/SIGINT ending in servoStop then
  stopScript.
Perception, the mirror, the monitor and the episode loop are the same for both.
"""
from __future__ import annotations

import contextlib
import json
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

from cbl_core.atomic import atomic_write_text
from cbl_core.checkpoint import committed_policy
from cbl_core.errors import CBLError

METHODS = ("gmm", "sac-gmm", "sac-gmm-baseline-poses", "sac-gmm-hap")
IC_STREAM = 77  # the bridge's own IC stream on the twin (eval_ic_seed(77, i)): no run trains on it
# s: the marker age allowed with `--camera ursim`. The emulator renders on the CPU (lavapipe,
# about 10 pictures/s at 1280x720, each 60 to 100 ms old when it arrives), slower than the
# 30 fps camera the default 0.2 s is set for; the run log records the override.
URSIM_MARKER_MAX_AGE = 0.3


def policy_file(task: str, method: str, checkpoint, connect=None) -> Path | None:
    """The policy the mirror refines: --checkpoint, else the task's committed one; none for
    the gmm and for a bridge on a live run (its learner's agent)."""
    if method == "gmm" or connect:
        return None
    if checkpoint is not None:
        return Path(checkpoint)
    path = committed_policy(task, method)
    if not path.is_file():
        raise CBLError(f"no committed policy for {method} on {task}: give --checkpoint")
    return path


@dataclass
class Cell:
    """What a bridge session runs against: the robot (a context manager giving the backend),
    the camera and its markers, what puts the scene back, and how time is told."""
    robot: object
    camera: object
    K: object
    dist: object
    marker_set: object
    mounts: dict
    limits: object
    ic_seed: object                       # episode index -> the IC (twin, ursim) or the index (a person)
    world: object = None                  # the twin's world (lock step), else None
    scene: object = None                  # what puts the scene back between episodes on a robot
    clock: object = None                  # the monitor's clock (the twin's own time), else wall clock
    hardware: bool = False
    report: dict = field(default_factory=dict)  # the cell's own report fields
    closers: list = field(default_factory=list)


def _marker_file(markers, run_dir: Path, spec: dict) -> Path:
    """--markers, else the cell's own layout written to RUN_DIR/M.yaml."""
    if markers:
        return Path(markers)
    import yaml

    path = run_dir / "M.yaml"
    atomic_write_text(path, yaml.safe_dump(spec))
    return path


def _twin_cell(task, discrepancy, seed, intrinsics, markers, run_dir) -> Cell:
    from actors.envs import eval_ic_seed
    from bridge.aruco_files import load_intrinsics, load_markers
    from bridge.safety import SafetyLimits
    from bridge.twin import TABLE_II, TwinDiscrepancy, TwinRobot, TwinWorld

    world = TwinWorld(task, TABLE_II if discrepancy == "table2" else TwinDiscrepancy(), seed=seed)
    cam = world.camera()
    K, dist = load_intrinsics(intrinsics) if intrinsics else (cam.K, cam.dist)
    return Cell(robot=TwinRobot(world), camera=cam, K=K, dist=dist,
                marker_set=load_markers(_marker_file(markers, run_dir, world.marker_spec())),
                mounts=world.mounts, limits=SafetyLimits(), ic_seed=lambda i: eval_ic_seed(seed, i), world=world,
                clock=lambda: world.time, report={"discrepancy": world.discrepancy.to_dict()},
                closers=[world.close])


def _hardware_cell(task, robot, camera, episodes, seed, intrinsics, markers, run_dir) -> Cell:
    from actors.envs import eval_ic_seed
    from bridge.aruco_files import load_intrinsics, load_markers
    from bridge.camera import OpenCVCamera, StreamCamera
    from bridge.rtde_backend import RTDEBackend
    from bridge.safety import SafetyLimits
    from bridge.scene_operator import PersonAtTheCell, UrsimScene
    from bridge.scenes import scene_for
    from bridge.session import SKILL_PERIOD

    host = robot[len("ur-rtde://"):] if robot.startswith("ur-rtde://") else ""
    if not host:
        raise CBLError(f"--robot must be ur-rtde://HOST or twin, got {robot!r}")
    if camera == "ursim":
        cam = StreamCamera(host)
        K, dist = cam.K, cam.dist
        marker_set = load_markers(_marker_file(markers, run_dir, cam.marker_spec))
        limits = SafetyLimits(marker_max_age=URSIM_MARKER_MAX_AGE, overrides=("marker_max_age",))
        scene, ic_seed = UrsimScene(host), (lambda i: eval_ic_seed(seed, i))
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
        limits, scene, ic_seed = SafetyLimits(), PersonAtTheCell(episodes), (lambda i: i)
    return Cell(robot=RTDEBackend(host, waypoint_period=SKILL_PERIOD), camera=cam, K=K, dist=dist,
                marker_set=marker_set, mounts=scene_for(task).mounts, limits=limits, ic_seed=ic_seed,
                scene=scene, hardware=True, closers=[cam.close, scene.close])


@contextlib.contextmanager
def _stopping_on_signals(bot):
    """SIGTERM or SIGINT while on a robot: servoStop, then stopScript (the backend's close),
    then exit 128 + the signal."""
    def stop(signum, frame):
        bot.close()
        raise SystemExit(128 + signum)
    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _episodes(cell: Cell, bot, mirror, episodes: int, refine_episodes: int, run_dir: Path, progress: bool,
              desc: str) -> tuple:
    """The episode loop: (results, the robot's own stats)."""
    from tqdm import tqdm

    from bridge.operator_key import OperatorKey
    from bridge.perception import ScenePerception
    from bridge.safety import SafetyMonitor
    from bridge.session import BridgeConfig, BridgeSession

    perception = ScenePerception(cell.marker_set, cell.K, cell.dist, cell.mounts)
    monitor = SafetyMonitor(cell.limits, bot, run_dir / "run.jsonl",
                            **({"clock": cell.clock} if cell.clock is not None else {}))
    key = None
    if cell.hardware:
        monitor.start_watchdog()
        key = OperatorKey(monitor)
        key.start()
    session = BridgeSession(bot, cell.camera, perception, mirror, monitor, world=cell.world, scene=cell.scene,
                            config=BridgeConfig(refine_episodes=refine_episodes))
    results, stats = [], {}
    try:
        for i in tqdm(range(episodes), desc=desc, disable=not progress):
            results.append(session.episode(cell.ic_seed(i)))
    finally:
        if key is not None:
            key.stop()
        monitor.close()
        if cell.hardware:
            stats = {**bot.stats(), "step_limit_mm": round(1000.0 * bot.speed * bot.period, 3),
                     "overruns": session.pacer.overruns}
    return results, stats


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
    from bridge.few_shot import FewShotConfig
    from bridge.mirror import SimMirror
    from bridge.scenes import scene_for
    from cbl_core.realtime import freeze_heap

    check_task(task)
    scene_for(task)
    if (robot == "twin") != (camera == "twin"):
        raise CBLError("--robot twin and --camera twin go together: the twin's camera sees the twin's scene")
    if camera == "ursim" and not robot.startswith("ur-rtde://"):
        raise CBLError("--camera ursim goes with --robot ur-rtde://HOST, the host where `cbl ursim` runs")
    if connect and method == "gmm":
        raise CBLError("--connect gives a policy to refine; the gmm method has none")
    policy = policy_file(task, method, checkpoint, connect)
    run_dir = Path(run_dir or f"runs/bridge-{time.strftime('%Y%m%d-%H%M%S')}")
    run_dir.mkdir(parents=True, exist_ok=True)
    link = None
    if connect:
        from bridge.learner_link import LearnerLink
        link = LearnerLink(connect, task, method, zenoh_config=zenoh_config, **(link_bounds or {}))
    try:
        if robot == "twin":
            cell = _twin_cell(task, discrepancy, seed, intrinsics, markers, run_dir)
        else:
            cell = _hardware_cell(task, robot, camera, episodes, seed, intrinsics, markers, run_dir)
        try:
            mirror = SimMirror(task, policy, method, FewShotConfig(), link=link)
            cell.closers.insert(0, mirror.close)
            if cell.hardware:
                freeze_heap()
            with cell.robot as bot, (_stopping_on_signals(bot) if cell.hardware else contextlib.nullcontext()):
                controller = dict(bot.controller)
                results, stats = _episodes(cell, bot, mirror, episodes, refine_episodes, run_dir,
                                           progress and not cell.hardware, f"bridge {method} {task}")
        finally:
            for close in cell.closers:
                close()
        extra = {**cell.report, **({"robot_stats": stats} if cell.hardware else {})}
        return _write_report(run_dir, results, task=task, method=method, robot=robot, camera=camera, policy=policy,
                             refine_episodes=refine_episodes, controller=controller, **extra,
                             ic_seeds=[r["ic_seed"] for r in results], **_source(link))
    finally:
        if link is not None:
            link.close()


def _source(link) -> dict:
    if link is None:
        return {}
    return {"connect": {"run": link.run, "bridge_id": link.bridge_id, "agent_version": link.version,
                        "agents_received": link.agents_received, "transitions_published": link.sent}}


def totals(episodes: list) -> dict:
    """A run's totals over its episodes (the report's `total`)."""
    import numpy as np

    n = len(episodes)

    def rate(key):
        known = [e[key] for e in episodes if e.get(key) is not None]
        return sum(map(bool, known)) / len(known) if known else (None if n else 0.0)

    def med(role, key):
        v = [e["perception_error"][role][key] for e in episodes
             if role in e["perception_error"] and e["perception_error"][role][key] is not None]
        return round(float(np.median(v)), 2) if v else None

    per_batch = [e["refinement_seconds_per_batch"] for e in episodes if e["refinement_seconds_per_batch"] is not None]
    roles = sorted({r for e in episodes for r in e["perception_error"]})
    mirror_s = sum(e["mirror_s"] for e in episodes)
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
              **extra, "episodes": results, "total": totals(results), "run_log": str(run_dir / "run.jsonl")}
    atomic_write_text(run_dir / "report.json", json.dumps(report, indent=2))
    return report
