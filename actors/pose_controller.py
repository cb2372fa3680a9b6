"""The pose-tracking controller: a target tool0 pose -> closed-form IK -> joint PD targets.

ManiSkill's own `pd_ee_pose` controller solves IK iteratively (slow on CPU and prone to
drifting between branches). This one uses the UR5's closed-form IK and picks, among the
solutions inside the joint limits, the one nearest the current configuration, so tracking
a smooth pose trajectory yields a smooth joint trajectory unless the pose path itself
forces a branch change. Poses are in the robot base frame (the UR controller's frame):
x, y, z in metres and an axis-angle rotation vector, tool flange frame, no TCP offset.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from gymnasium import spaces

from cbl_core import ur5_kinematics as kin
from mani_skill.agents.controllers.pd_joint_pos import PDJointPosController, PDJointPosControllerConfig

# The joint position drive of the arm (N m/rad, N m s/rad; forces capped at the UR5's
# rated torques in ur5_agent) and the control rate it is commanded at (tasks/common.py).
DRIVE_STIFFNESS = 4e3
DRIVE_DAMPING = 4e2
CONTROL_FREQ = 20

# Bounds of the action space: the UR5's reach (0.85 m) around the base, any rotation.
POSE_LOW = np.array([-1.0, -1.0, -0.5, -np.pi, -np.pi, -np.pi], dtype=np.float32)
POSE_HIGH = np.array([1.0, 1.0, 1.2, np.pi, np.pi, np.pi], dtype=np.float32)


class PDTool0PoseIKController(PDJointPosController):
    """Action: tool0 pose [x, y, z, rx, ry, rz] in the base frame; holds the last target when
    the pose is unreachable (counted in `ik_failures`)."""

    config: "PDTool0PoseIKControllerConfig"

    def _initialize_action_space(self):
        self.single_action_space = spaces.Box(POSE_LOW, POSE_HIGH, dtype=np.float32)
        self.ik_failures = 0

    def set_action(self, action):
        action = self._preprocess_action(action)
        pose = action.detach().cpu().numpy().astype(np.float64)
        q_now = self.qpos.detach().cpu().numpy().astype(np.float64)
        q_ik, ok = kin.nearest_ik(pose, q_now)
        ok = np.asarray(ok, bool)
        if self._target_qpos is None:
            self._target_qpos = self.qpos.clone()
        prev = self._target_qpos.detach().cpu().numpy().astype(np.float64)
        target = np.where(ok[:, None], q_ik, prev)
        self.ik_failures += int((~ok).sum())
        self._step = 0
        self._start_qpos = self.qpos
        self._target_qpos = torch.as_tensor(target, dtype=self.qpos.dtype, device=self.device)
        self.set_drive_targets(self._target_qpos)


@dataclass
class PDTool0PoseIKControllerConfig(PDJointPosControllerConfig):
    """Joint PD gains as for `pd_joint_pos`; `lower`/`upper` are unused (pass None)."""
    controller_cls = PDTool0PoseIKController


def track_poses(poses: np.ndarray, q_start: np.ndarray,
                references: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Joint targets (T, 6) for a tool0 pose sequence (T, 6), each the IK solution nearest
    the previous target (the first nearest `q_start`); where a pose is unreachable the
    previous target is held and `ok` is False. The same choice `PDTool0PoseIKController`
    makes step by step, with one vectorised IK call for the whole sequence. `references`
    (T, 6): each pose's solution is the one nearest its reference instead (a roadmap's
    configurations: its IK branch), unwrapped next to the previous target."""
    res = kin.ik_within_limits(poses)
    out = np.empty((len(poses), 6))
    ok = np.zeros(len(poses), bool)
    q = np.asarray(q_start, float)
    for i in range(len(poses)):
        valid = res.valid[i]
        if valid.any():
            d = kin.joint_delta(res.q[i][valid], q)
            near = d if references is None else kin.joint_delta(res.q[i][valid], references[i])
            best = np.argmin(np.abs(near).max(1))
            q_new = q + d[best]
            if np.all((q_new >= kin.JOINT_LOWER) & (q_new <= kin.JOINT_UPPER)):
                q, ok[i] = q_new, True
        out[i] = q
    return out, ok


def tracking_lag(dt: float = 1.0 / CONTROL_FREQ) -> float:
    """The fraction of its error a joint closes in one control step of `dt` seconds. The
    joint drive (stiffness 4e3, damping 4e2) is so overdamped that the links' inertia
    hardly matters: it is a first-order lag of time constant damping / stiffness = 0.1 s,
    which closes 1 - exp(-0.05 / 0.1) = 39% of the error per 50 ms step."""
    return float(1.0 - np.exp(-dt * DRIVE_STIFFNESS / DRIVE_DAMPING))


def predict_tracking(targets: np.ndarray, q_start: np.ndarray, lag: float | None = None) -> np.ndarray:
    """(T, 6) the joint configurations the arm reaches at the end of each control step
    while the drive tracks `targets` (T, 6) from `q_start`, in free motion (a contact,
    with the cube or an obstacle, changes what follows). The constraint checks the tool
    there: the arm lags the commanded poses and cuts their corners by millimetres, as
    far as the tools work from the obstacles (docs/hap.md, the audit)."""
    a = tracking_lag() if lag is None else lag
    q = np.asarray(q_start, float).copy()
    out = np.empty((len(targets), 6))
    for i, target in enumerate(np.asarray(targets, float)):
        q = q + a * (target - q)
        out[i] = q
    return out
