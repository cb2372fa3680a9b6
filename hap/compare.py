"""Why HAP: joint-space smoothness of short task-space moves, with and without subspaces.

For random pairs of nearby roadmap poses (within `2 x radius`), a straight task-space
segment between them is sampled at `samples` poses, linear in position and geodesic in
orientation. Each sample is snapped to its nearest pose of a set, and the snapped poses
are followed in joint space:
- `hap`: the roadmap (largest subspace), each pose with its locked configuration;
- `free_ik`: the baseline pose set, each pose with any one of its valid IK solutions,
  drawn at random: a planner with free IK choice and no notion of subspaces;
- `nearest_ik` (for reference): the baseline set, each pose with the valid solution
  nearest the previous configuration: greedy tracking, which is smooth until the greedy
  choice has to jump branch.
Reported per method: the joint-space path length (sum of L2 steps, rad) and the largest
single-joint jump (L-inf, rad), as mean / median / max over the pairs.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from cbl_core import ur5_kinematics as kin
from cbl_core.errors import CBLError

from .graph import joint_delta
from .metric import pose_embedding
from .roadmap import Roadmap


def _segment(a: np.ndarray, b: np.ndarray, samples: int) -> np.ndarray:
    Ra, Rb = kin.axis_angle_to_matrix(a[3:]), kin.axis_angle_to_matrix(b[3:])
    rel = kin.matrix_to_axis_angle(Ra.T @ Rb)
    t = np.linspace(0, 1, samples)
    pos = a[:3] + (b[:3] - a[:3]) * t[:, None]
    rot = kin.matrix_to_axis_angle(Ra @ kin.axis_angle_to_matrix(rel * t[:, None]))
    return np.concatenate([pos, rot], 1)


def _path_stats(qs: np.ndarray) -> tuple[float, float]:
    d = joint_delta(qs[1:], qs[:-1])
    return float(np.linalg.norm(d, axis=1).sum()), float(np.abs(d).max()) if len(d) else 0.0


def _summary(v: list) -> dict:
    v = np.asarray(v)
    return {"mean": float(v.mean()), "median": float(np.median(v)), "max": float(v.max())}


def smoothness_comparison(rm: Roadmap, pairs: int = 300, samples: int = 12, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    road = np.flatnonzero(rm.roadmap_mask)
    emb_all = pose_embedding(rm.poses)
    tree_road, tree_all = cKDTree(emb_all[road]), cKDTree(emb_all)
    radius = 2 * float(rm.meta["params"]["radius"])
    out = {k: {"length": [], "max_jump": []} for k in ("hap", "free_ik", "nearest_ik")}
    used = 0
    for _ in range(pairs * 20):
        if used == pairs:
            break
        i = int(rng.choice(road))
        near = tree_road.query_ball_point(emb_all[i], radius)
        near = [road[k] for k in near if road[k] != i]
        if not near:
            continue
        j = int(rng.choice(near))
        seg = _segment(rm.poses[i], rm.poses[j], samples)
        emb = pose_embedding(seg)
        hap_idx = road[tree_road.query(emb)[1]]
        base_idx = tree_all.query(emb)[1]
        paths = {"hap": rm.q[hap_idx]}
        free, greedy = [], []
        for n, k in enumerate(base_idx):
            sols = rm.ik_q[k][rm.ik_valid[k]]
            free.append(sols[rng.integers(len(sols))])
            if n == 0:
                greedy.append(rm.q[i])  # start where HAP starts
            else:
                d = np.abs(joint_delta(sols, greedy[-1][None])).max(1)
                greedy.append(greedy[-1] + joint_delta(sols[np.argmin(d)], greedy[-1]))
        paths["free_ik"], paths["nearest_ik"] = np.asarray(free), np.asarray(greedy)
        for k, qs in paths.items():
            length, jump = _path_stats(qs)
            out[k]["length"].append(length)
            out[k]["max_jump"].append(jump)
        used += 1
    if used == 0:
        raise CBLError("roadmap too small to compare: no pose has a roadmap neighbour")
    return {"pairs": used, "samples": samples,
            **{k: {"length_rad": _summary(v["length"]), "max_jump_rad": _summary(v["max_jump"])}
               for k, v in out.items()}}
