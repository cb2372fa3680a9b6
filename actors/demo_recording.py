"""Recording, loading and replaying demonstrations in ManiSkill's trajectory format.

`record_demos` runs the scripted demonstrator through ManiSkill's `RecordEpisode` wrapper
(joint-position actions, environment states, rewards), keeps only the episodes that
succeed without collision, and moves `trajectory.h5` / `trajectory.json` into the output
directory only when everything is written, so an interrupted run leaves no partial file.

`load_demos` reads them back with ManiSkill's own utilities and returns, per episode, the
joint trajectory and the tool0 pose trajectory (UR base frame) that the skill model fits.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cbl_core import ur5_kinematics as kin
from cbl_core.atomic import atomic_path, staging_dir
from cbl_core.errors import CBLError

from . import demonstrator
from .envs import check_seed, check_task, make_env
from .tasks import TASK_IDS

TRAJ_NAME = "trajectory"
ROBOT_UID = "ur5_pusher"


def record_demos(task: str, num: int, seed: int, out_dir, max_attempts: int | None = None,
                 progress: bool = True) -> dict:
    """Record `num` successful demonstrations, trying ICs seed, seed+1, ...

    Returns {"task", "saved", "attempts", "failed", "collided", "success_rate", "h5", "json"}.
    """
    from mani_skill.utils.wrappers.record import RecordEpisode
    from tqdm import tqdm

    check_task(task)
    check_seed(seed)
    if num < 1:
        raise CBLError(f"--num must be at least 1, got {num}")
    max_attempts = max_attempts or 3 * num
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise CBLError(f"--out {out_dir} exists and is not a directory")
    env = make_env(task, control_mode="pd_joint_pos")
    saved = failed = collided = attempts = 0
    with staging_dir(out_dir) as tmp:
        rec = RecordEpisode(env, str(tmp), trajectory_name=TRAJ_NAME, save_video=False,
                            save_on_reset=False, source_type="motion_planning",
                            source_desc="cbl scripted demonstrator: waypoints + closed-form IK")
        bar = tqdm(total=num, desc=f"demos {task}", unit="demo", disable=not progress)
        while saved < num and attempts < max_attempts:
            check_seed(seed + attempts)
            result = demonstrator.run_episode(rec, seed + attempts)
            attempts += 1
            rec.flush_trajectory(save=result["success"])
            if result["success"]:
                saved += 1
                bar.update(1)
            else:
                failed += 1
                collided += int(result["collision"])
            bar.set_postfix(success_rate=f"{saved / attempts:.0%}")
        bar.close()
        rec.close()
        if saved == 0:
            raise CBLError(f"the demonstrator solved none of {attempts} initial conditions of {task}")
        out_dir.mkdir(parents=True, exist_ok=True)
        for ext in ("h5", "json"):
            os.replace(tmp / f"{TRAJ_NAME}.{ext}", out_dir / f"{TRAJ_NAME}.{ext}")
    return {"task": task, "saved": saved, "attempts": attempts, "failed": failed,
            "collided": collided, "success_rate": saved / attempts,
            "h5": str(out_dir / f"{TRAJ_NAME}.h5"), "json": str(out_dir / f"{TRAJ_NAME}.json")}


@dataclass
class Demo:
    """One demonstration: joint and tool0 pose trajectories, one row per control step."""
    episode_id: int
    seed: int
    qpos: np.ndarray  # (T, 6)
    tool0_poses: np.ndarray  # (T, 6) x, y, z, rx, ry, rz in the UR base frame
    actions: np.ndarray  # (T-1, 6) joint-position targets
    success: bool


def _paths(path) -> tuple[Path, Path]:
    path = Path(path)
    if path.is_dir():
        path = path / f"{TRAJ_NAME}.h5"
    h5 = path.with_suffix(".h5")
    js = path.with_suffix(".json")
    for p in (h5, js):
        if not p.is_file():
            raise CBLError(f"demonstration file {p} not found")
    return h5, js


def load_demo_index(path) -> tuple[Path, dict]:
    """(h5 path, the trajectory JSON) after checking that it is a CBL demonstration set."""
    from mani_skill.utils.io_utils import load_json

    h5, js = _paths(path)
    try:
        meta = load_json(str(js))
    except (ValueError, OSError, UnicodeDecodeError) as e:
        raise CBLError(f"{js} is not a readable trajectory JSON ({e.__class__.__name__})") from None
    env_id = (meta.get("env_info") or {}).get("env_id") if isinstance(meta, dict) else None
    if env_id not in TASK_IDS:
        raise CBLError(f"{js} is not a CBL demonstration set (env_id {env_id!r})")
    if not isinstance(meta.get("episodes"), list) or not meta["episodes"]:
        raise CBLError(f"{js} lists no episodes")
    return h5, meta


def load_demos(path) -> tuple[str, list[Demo]]:
    """(task id, demonstrations) from a trajectory .h5/.json pair or their directory."""
    import h5py

    h5, meta = load_demo_index(path)
    demos = []
    try:
        with h5py.File(h5, "r") as f:
            for ep in meta["episodes"]:
                key = f"traj_{ep['episode_id']}"
                if key not in f:
                    raise CBLError(f"{h5} lacks {key} listed in its JSON")
                state = np.asarray(f[key]["env_states"]["articulations"][ROBOT_UID])
                # ManiSkill articulation state: root pose (7), root vel (3), ang vel (3), qpos, qvel.
                qpos = state[:, 13:19].astype(np.float64)
                actions = np.asarray(f[key]["actions"], dtype=np.float64)
                if not (np.isfinite(qpos).all() and np.isfinite(actions).all()):
                    raise CBLError(f"{h5} {key} holds NaN or infinite values")
                demos.append(Demo(int(ep["episode_id"]), int(ep.get("episode_seed", -1)), qpos,
                                  kin.fk(qpos), actions, bool(ep.get("success", False))))
    except (OSError, KeyError) as e:
        raise CBLError(f"{h5} is not a readable CBL trajectory file ({e.__class__.__name__}: {e})") from None
    return meta["env_info"]["env_id"], demos


def replay_demo(path, episode: int, out_file, every: int = 2, progress: bool = True) -> dict:
    """Re-run one recorded episode's actions from its seed, rendering every `every` steps
    into a GIF or MP4. Returns {"task", "episode", "frames", "success", "recorded_success"}."""
    import h5py
    import imageio.v2 as imageio
    from tqdm import tqdm

    h5, meta = load_demo_index(path)
    eps = {int(e["episode_id"]): e for e in meta["episodes"]}
    if episode not in eps:
        raise CBLError(f"episode {episode} not in {h5} (it holds {sorted(eps)[:5]}...)")
    out_file = Path(out_file)
    if out_file.suffix.lower() not in (".gif", ".mp4"):
        raise CBLError(f"--out must end in .gif or .mp4, got {out_file.name}")
    task = meta["env_info"]["env_id"]
    ep = eps[episode]
    try:
        with h5py.File(h5, "r") as f:
            actions = np.asarray(f[f"traj_{episode}"]["actions"], dtype=np.float32)
    except (OSError, KeyError) as e:
        raise CBLError(f"{h5} is not a readable CBL trajectory file ({e.__class__.__name__})") from None
    env = make_env(task, control_mode=meta["env_info"]["env_kwargs"].get("control_mode", "pd_joint_pos"),
                   render_mode="rgb_array")
    env.reset(**(ep.get("reset_kwargs") or {"seed": ep["episode_seed"]}))
    frames = [env.render()[0].cpu().numpy()]
    info = {}
    for i, a in enumerate(tqdm(actions, desc=f"replay {task}#{episode}", disable=not progress)):
        _, _, _, _, info = env.step(a)
        if i % every == every - 1 or i == len(actions) - 1:
            frames.append(env.render()[0].cpu().numpy())
    env.close()
    with atomic_path(out_file) as tmp:
        if out_file.suffix.lower() == ".gif":
            imageio.mimsave(tmp, frames, format="GIF", duration=1000 * every * demonstrator.CONTROL_DT, loop=0)
        else:
            imageio.mimsave(tmp, frames, format="FFMPEG", fps=int(1 / (every * demonstrator.CONTROL_DT)))
    return {"task": task, "episode": episode, "frames": len(frames),
            "success": bool(info.get("success", False)), "recorded_success": bool(ep.get("success", False)),
            "out": str(out_file)}


def render_scene(task: str, seed: int, out_file) -> dict:
    """Render the task's initial scene for `seed` to a PNG."""
    import imageio.v2 as imageio

    check_task(task)
    check_seed(seed)
    out_file = Path(out_file)
    if out_file.suffix.lower() != ".png":
        raise CBLError(f"--out must end in .png, got {out_file.name}")
    env = make_env(task, render_mode="rgb_array")
    env.reset(seed=seed)
    img = env.render()[0].cpu().numpy()
    env.close()
    with atomic_path(out_file) as tmp:
        imageio.imwrite(tmp, img, format="PNG")
    return {"task": task, "seed": seed, "out": str(out_file), "shape": list(img.shape)}
