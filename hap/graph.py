"""HAP step 2: the task-space graph and the joint-space checks on its edges.

Two poses are neighbours when they are within `radius` of each other (metric.py, found
with a KD-tree) and the straight segment between them is collision-free. "Straight" means
linear in position and geodesic in orientation. "Collision-free" means the tool tip keeps
the pusher's radius and the flange keeps the wrist's radius from every obstacle, checked at
SEGMENT_SAMPLES points.

`MotionChecker` answers the question the subspace growth asks of every edge: which IK
solution of the neighbour is nearest (L-inf) to the current configuration, and is the
interpolated joint motion to it collision-free? It interpolates every `joint_step` rad
(L-inf) and checks each intermediate configuration against the full robot model. Its
answers are cached per (pose, solution), because every root and every subspace asks them
again.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from cbl_core import ur5_kinematics as kin
from cbl_core.ur5_collision import Box, UR5CollisionModel
from cbl_core.ur5_model import CAPSULES, PUSHER_LENGTH, PUSHER_RADIUS

from .pose_set import PoseSet

SEGMENT_SAMPLES = 5
WRIST_RADIUS = max(c.radius for c in CAPSULES if c.link == "wrist_3_link")
joint_delta = kin.joint_delta  # re-exported: the subspace growth's notion of a joint move


def _clearance(points: np.ndarray, boxes: list[Box]) -> np.ndarray:
    out = np.full(points.shape[:-1], np.inf)
    for b in boxes:
        out = np.minimum(out, b.distance(points))
    return out


def task_space_graph(ps: PoseSet, radius: float, obstacles: list[Box]) -> tuple[np.ndarray, np.ndarray]:
    """(pairs (E, 2) int, adjacency as CSR (indptr, indices)) of the neighbour graph."""
    pairs = cKDTree(ps.embedding).query_pairs(radius, output_type="ndarray")
    if len(pairs) and obstacles:
        a, b = ps.poses[pairs[:, 0]], ps.poses[pairs[:, 1]]
        Ra, Rb = kin.axis_angle_to_matrix(a[:, 3:]), kin.axis_angle_to_matrix(b[:, 3:])
        rel = kin.matrix_to_axis_angle(np.einsum("nji,njk->nik", Ra, Rb))
        ok = np.ones(len(pairs), bool)
        for t in np.linspace(0, 1, SEGMENT_SAMPLES + 2)[1:-1]:
            flange = a[:, :3] + (b[:, :3] - a[:, :3]) * t
            R = Ra @ kin.axis_angle_to_matrix(rel * t)
            tip = flange + R[:, :, 2] * PUSHER_LENGTH
            ok &= _clearance(tip, obstacles) > PUSHER_RADIUS
            ok &= _clearance(flange, obstacles) > WRIST_RADIUS
        pairs = pairs[ok]
    n = len(ps.poses)
    both = np.concatenate([pairs, pairs[:, ::-1]]) if len(pairs) else np.zeros((0, 2), int)
    order = np.lexsort((both[:, 1], both[:, 0]))
    both = both[order]
    indptr = np.concatenate([[0], np.cumsum(np.bincount(both[:, 0], minlength=n))])
    return pairs, (indptr, both[:, 1].astype(np.int64))


class MotionChecker:
    """Nearest-solution transitions along graph edges, with collision-checked motion."""

    def __init__(self, ps: PoseSet, adjacency, obstacles: list[Box], epsilon: float,
                 joint_step: float, model: UR5CollisionModel | None = None):
        self.ps, self.obstacles = ps, obstacles
        self.indptr, self.indices = adjacency
        self.epsilon, self.joint_step = float(epsilon), float(joint_step)
        self.model = model or UR5CollisionModel()
        self._cache: dict = {}
        self.motions_checked = 0

    def neighbours(self, i: int) -> np.ndarray:
        return self.indices[self.indptr[i]:self.indptr[i + 1]]

    def transitions(self, i: int, q_i: np.ndarray, sol_i: int):
        """For every neighbour j of pose i locked at q_i (its solution sol_i): the nearest
        valid solution b_j, the configuration q_i + delta (2pi-consistent with q_i), the
        L-inf distance, and whether the move is allowed (< epsilon, collision-free)."""
        key = (i, sol_i)
        if key not in self._cache:
            self._cache[key] = self._compute(i, self.ps.ik_q[i, sol_i])
        nb, b, delta, dist, ok = self._cache[key]
        q_new = q_i + delta
        inside = np.all((q_new >= kin.JOINT_LOWER) & (q_new <= kin.JOINT_UPPER), axis=1)
        return nb, b, q_new, dist, ok & inside

    def _compute(self, i: int, q_ref: np.ndarray):
        nb = self.neighbours(i)
        cand = self.ps.ik_q[nb]  # (n, 8, 6), NaN where invalid
        d = joint_delta(cand, q_ref[None, None])
        linf = np.where(self.ps.ik_valid[nb], np.abs(d).max(-1), np.inf)
        b = np.argmin(linf, 1)
        rows = np.arange(len(nb))
        dist = linf[rows, b]
        delta = d[rows, b]
        ok = dist < self.epsilon
        if ok.any():
            ok[ok] = self.motion_free(q_ref, delta[ok])
        return nb, b, np.nan_to_num(delta), dist, ok

    def motion_free(self, q_from: np.ndarray, deltas: np.ndarray) -> np.ndarray:
        """Is q_from + s * delta collision-free for s in (0, 1)? (one answer per delta)."""
        steps = np.maximum(1, np.ceil(np.abs(deltas).max(1) / self.joint_step).astype(int))
        owner = np.repeat(np.arange(len(deltas)), steps - 1)
        if len(owner) == 0:
            return np.ones(len(deltas), bool)
        start = np.repeat(np.cumsum(steps - 1) - (steps - 1), steps - 1)
        k = np.arange(len(owner)) - start + 1
        s = k / steps[owner]
        q = q_from[None] + deltas[owner] * s[:, None]
        self.motions_checked += len(deltas)
        hit = self.model.in_collision(q, self.obstacles)
        return ~np.bincount(owner, weights=hit, minlength=len(deltas)).astype(bool)
