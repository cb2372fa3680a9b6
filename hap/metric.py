"""The pose distance HAP uses for neighbourhoods and for the constraint query.

    d(p1, p2) = sqrt(|x1 - x2|^2 + (w * 2 sin(theta / 2))^2)

where theta is the rotation angle between the two orientations and w = ORIENTATION_WEIGHT
metres per radian. 2 sin(theta/2) is the chordal rotation distance, equal to theta to
within 1% below 30 degrees. w is the pusher's length (0.13 m), so the orientation term is
about how far a rotation about the flange moves the tool tip: a 10 degree turn counts
like 2.3 cm.

This metric is Euclidean in the 12-D embedding [x, (w / sqrt 2) vec(R)], because
|R1 - R2|_F^2 = 8 sin^2(theta/2). KD-trees on that embedding therefore answer nearest and
radius queries exactly.
"""
from __future__ import annotations

import numpy as np

from cbl_core import ur5_kinematics as kin
from cbl_core.ur5_model import PUSHER_LENGTH

ORIENTATION_WEIGHT = PUSHER_LENGTH  # m per rad


def pose_embedding(poses: np.ndarray, weight: float = ORIENTATION_WEIGHT) -> np.ndarray:
    """(N, 6) poses [x, y, z, rx, ry, rz] -> (N, 12) points with the metric above."""
    poses = np.asarray(poses, float).reshape(-1, 6)
    R = kin.axis_angle_to_matrix(poses[:, 3:]).reshape(-1, 9)
    return np.concatenate([poses[:, :3], R * (weight / np.sqrt(2.0))], 1)


def pose_metric(p1: np.ndarray, p2: np.ndarray, weight: float = ORIENTATION_WEIGHT) -> np.ndarray:
    """The weighted pose distance between batches of poses."""
    return np.linalg.norm(pose_embedding(p1, weight) - pose_embedding(p2, weight), axis=-1)
