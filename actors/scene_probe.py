"""`cbl hap probe`: would an obstacle give HAP something to do, before a roadmap is built?

HAP's three cheap checks (issue 29, `cbl hap info` and `cbl hap audit`) need a roadmap,
and the shelf's takes 12 minutes to build. This probe answers the question behind checks
2 and 3 in seconds, from the analytic UR5 model alone, for the task's scene plus any
boxes a scene designer adds:
- the skill's poses under uniform exploration, delta theta in [-1, 1] at every decision
  in the delta-theta scale of `settings`. They need no simulator: f_theta depends on
  time and theta only (skill_model.SkillModel). Each batch is tracked by the controller's
  own choice (`pose_controller.track_poses`, the IK branch nearest the arm's
  configuration), from the task's start configuration, the next batch from where the last
  ended, up to the first batch whose tracked arm touches an obstacle (the episode ends
  there);
- a batch is `admitted` by the exact-pose baseline when every pose has some IK solution
  inside the joint limits that is free of every obstacle: the paper's baseline poses,
  without the grid;
- of the admitted batches, `tracked_arm_collides` counts those whose tracked arm links
  (the tool left out) touch an obstacle or the arm itself, and `tracked_jumps` those whose
  joint targets step by more than epsilon: check 3's numerator. In an admitted batch
  every pose has a free solution, so such a batch is one a constraint that knows the
  branch (HAP) can refuse and the baseline cannot: `bad_fraction_of_all` (over every
  batch) estimates check 2 from above, `bad_fraction_of_admitted` check 3;
- `demo_clearance` and `gmm_clearance`: the smallest clearance, in the analytic model, of
  the recorded demonstrations' arm (their joint paths) and of the tracked base trajectory
  from each obstacle. An obstacle the demonstrations pass by 1 cm changes nothing they
  showed; a negative one hits them.

The audit (cbl/experiments/hap_audit.py) remains the measurement: it runs the simulator, both
explorations and the grid's constraints. This is a designer's estimate, and its uniform
exploration is the wider of the audit's two.
"""
from __future__ import annotations

import time

import numpy as np

from cbl_core import ur5_kinematics as kin
from cbl_core.errors import CBLError
from cbl_core.refinement import ThetaRefinement
from cbl_core.ur5_collision import Box, UR5CollisionModel
from cbl_core.ur5_model import CAPSULES, TOOL_LINK
from hap.build import HAPParams

from .envs import check_seed, check_task
from .pose_controller import track_poses
from .skill_episode import default_config
from .skills import base_skill_model, demos_dir

DEFAULT_EPSILON = HAPParams.epsilon  # rad: HAP's default joint step between neighbours


def parse_box(text: str, name: str) -> Box:
    """A box from 'cx,cy,cz,hx,hy,hz' (centre and half sizes, m, UR base frame)."""
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) != 6 or not all(np.isfinite(v)) or min(v[3:]) <= 0:
        raise CBLError(f"--add-box must be cx,cy,cz,hx,hy,hz (six numbers, positive half sizes), got {text!r}")
    return Box(name, tuple(v[:3]), tuple(v[3:]))


def start_qpos(task: str) -> np.ndarray:
    """The configuration the task's episodes start in (its rest_qpos, else the agent's rest)."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    from .ur5_agent import REST_QPOS

    rest = getattr(REGISTERED_ENVS[task].cls, "rest_qpos", None)
    return np.asarray(REST_QPOS if rest is None else rest, float)


def _explored_batches(task: str, episodes: int, seed: int, settings: str, boxes: list, arm) -> list:
    """[(poses (N, 6), tracked joint targets (N, 6), q before the batch)] under uniform exploration."""
    model = base_skill_model(task)
    cfg = default_config(task, settings=settings)
    refinement = ThetaRefinement(model, cfg.delta)
    phases = np.linspace(0.0, 1.0, cfg.batch_steps * cfg.batches)
    rng = np.random.default_rng(seed)
    q0 = start_qpos(task)
    out = []
    for _ in range(episodes):
        refinement.reset()
        q = q0
        for b in range(cfg.batches):
            theta = refinement.apply(rng.uniform(-1.0, 1.0, refinement.action_dim))
            poses = model.to_poses(model.regress(phases[b * cfg.batch_steps:(b + 1) * cfg.batch_steps], theta))
            targets, _ = track_poses(poses, q)
            out.append((poses, targets, q))
            if arm.in_collision(targets, boxes).any():
                break
            q = targets[-1]
    return out


def _clearances(q: np.ndarray, boxes: list, model: UR5CollisionModel) -> dict:
    return {b.name: round(float(model.obstacle_clearance(q, [b]).min()), 4) for b in boxes}


def probe_scene(task: str, extra_boxes: list | None = None, episodes: int = 150, seed: int = 0,
                settings: str = "paper", epsilon: float = DEFAULT_EPSILON) -> dict:
    """The probe's figures (module docstring) for `task`'s HAP obstacles plus `extra_boxes`."""
    from .demo_recording import load_demos
    from .hap_spaces import task_space

    check_task(task), check_seed(seed)
    if episodes < 1:
        raise CBLError(f"--episodes must be at least 1, got {episodes}")
    t0 = time.perf_counter()
    boxes = list(task_space(task).obstacles) + list(extra_boxes or [])
    full = UR5CollisionModel()
    arm = UR5CollisionModel([c for c in CAPSULES if c.link != TOOL_LINK])
    batches = _explored_batches(task, episodes, seed, settings, boxes, full)
    admitted = arm_hits = jumps = bad = 0
    for poses, targets, q_before in batches:
        res = kin.ik_within_limits(poses)
        free = (~full.in_collision(res.q.reshape(-1, 6), boxes)).reshape(len(poses), 8) & res.valid
        if not free.any(1).all():
            continue
        admitted += 1
        hit = bool(arm.in_collision(targets, boxes).any())
        jump = bool(np.abs(np.diff(np.vstack([q_before, targets]), axis=0)).max() > epsilon)
        arm_hits, jumps, bad = arm_hits + hit, jumps + jump, bad + (hit or jump)
    _, demos = load_demos(demos_dir(task))
    demo_q = np.concatenate([d.qpos for d in demos])
    model = base_skill_model(task)
    cfg = default_config(task, settings=settings)
    base_poses = model.to_poses(model.regress(np.linspace(0.0, 1.0, cfg.batch_steps * cfg.batches),
                                              ThetaRefinement(model, cfg.delta).base))
    base_q, _ = track_poses(base_poses, start_qpos(task))

    return {"task": task, "episodes": episodes, "seed": seed, "settings": settings, "epsilon": epsilon,
            "obstacles": [b.to_json() for b in boxes], "batches": len(batches), "admitted_batches": admitted,
            "tracked_arm_collides": arm_hits, "tracked_jumps": jumps,
            "bad_fraction_of_admitted": float(bad / admitted) if admitted else None,
            "bad_fraction_of_all": float(bad / len(batches)),
            "demo_clearance": _clearances(demo_q, boxes, full), "gmm_clearance": _clearances(base_q, boxes, full),
            "seconds": round(time.perf_counter() - t0, 1)}
