"""HAP step 1: the discrete task-space pose set and the valid IK solutions of each pose.

A pose set is a grid of tool0 positions (UR base frame) times a list of tool orientations.
Each pose keeps the IK solutions that lie inside the joint limits and are collision-free
against the task's static obstacles and the robot itself (`cbl_core.ur5_collision`, the
URDF's own capsules); poses with none are dropped. What is left is also the paper's
"baseline poses" set: every pose with at least one valid IK solution.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field

import numpy as np

from cbl_core import ur5_kinematics as kin
from cbl_core.ur5_collision import UR5CollisionModel

from .metric import pose_embedding


@dataclass
class TaskSpace:
    """What HAP needs to know about a task: no simulator, just geometry."""
    task: str
    lower: tuple  # (3,) grid corner of tool0 positions, m
    upper: tuple  # (3,) opposite corner, m
    resolution: float  # grid spacing, m
    orientations: list  # rotation vectors (axis-angle) of the tool orientations
    obstacles: list = field(default_factory=list)  # [Box]
    notes: str = ""

    def to_json(self) -> dict:
        d = asdict(self)
        d["obstacles"] = [b.to_json() for b in self.obstacles]
        d["orientations"] = np.asarray(self.orientations, float).tolist()
        d["lower"], d["upper"] = list(map(float, self.lower)), list(map(float, self.upper))
        return d

    def fingerprint_text(self) -> str:
        return json.dumps(self.to_json(), sort_keys=True)

    def grid_positions(self) -> np.ndarray:
        axes = [np.arange(lo, hi + 1e-9, self.resolution) for lo, hi in zip(self.lower, self.upper)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)

    def grid_poses(self) -> np.ndarray:
        """All grid poses (P, 6): every position with every orientation."""
        pos = self.grid_positions()
        rot = np.asarray(self.orientations, float).reshape(-1, 3)
        return np.concatenate([np.repeat(pos, len(rot), 0), np.tile(rot, (len(pos), 1))], 1)


@dataclass
class PoseSet:
    poses: np.ndarray  # (M, 6) poses with at least one valid IK solution
    ik_q: np.ndarray  # (M, 8, 6) IK solutions, wrapped to (-pi, pi]
    ik_valid: np.ndarray  # (M, 8) inside the limits and collision-free
    grid_size: int  # poses in the grid before filtering

    @property
    def embedding(self) -> np.ndarray:
        return pose_embedding(self.poses)


def build_pose_set(space: TaskSpace, model: UR5CollisionModel | None = None) -> PoseSet:
    model = model or UR5CollisionModel()
    grid = space.grid_poses()
    res = kin.ik_within_limits(grid)
    q, valid = res.q, res.valid.copy()
    flat = q.reshape(-1, 6)
    idx = np.flatnonzero(valid.reshape(-1))
    free = ~model.in_collision(flat[idx], space.obstacles)
    valid.reshape(-1)[idx] = free
    keep = valid.any(1)
    q = np.where(valid[..., None], q, np.nan)[keep]
    return PoseSet(grid[keep], q, valid[keep], len(grid))
