"""The emulated arms' kinematics and the two controller models `cbl ursim` offers.

A generic standard-DH forward kinematics (T_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i), the
convention of cbl_core.ur5_kinematics) serves both arms; a test checks it against
cbl_core's UR5 FK. Inverse kinematics: the UR5 uses cbl_core's analytic nearest_ik (the
branch nearest the current joints, as a real servoL/movel stays on its branch); other arms
use damped least squares from the current joints, which also stays on the branch.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cbl_core import ur5_kinematics as K

ALPHA = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])


@dataclass(frozen=True)
class Model:
    name: str            # ur5 | ur5e
    series: str          # what the ready line says
    frequency: float     # Hz: the servo period and the RTDE maximum
    version: tuple       # RTDE get-controller-version: major, minor, bugfix, build
    polyscope: str       # the dashboard's PolyscopeVersion answer
    serial: str
    d: tuple
    a: tuple


MODELS = {
    "ur5": Model("ur5", "CB-series", 125.0, (3, 15, 8, 106339),
                 "URSoftware 3.15.8.106339 (Nov 15 2022)", "2019301234",
                 tuple(K.DH_D), tuple(K.DH_A)),
    "ur5e": Model("ur5e", "e-Series", 500.0, (5, 11, 0, 108249),
                  "URSoftware 5.11.0.108249 (Feb 21 2023)", "20205501234",
                  (0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996), (0.0, -0.425, -0.3922, 0.0, 0.0, 0.0)),
}


def dh_fk(q, d, a, alpha=ALPHA) -> np.ndarray:
    """Flange transforms (..., 4, 4) of joints q (..., 6) for standard DH parameters
    (batched: the servo loop's Jacobian and snapshot take one call each)."""
    q = np.asarray(q, float)
    T = np.broadcast_to(np.eye(4), q.shape[:-1] + (4, 4)).copy()
    for i in range(6):
        c, s = np.cos(q[..., i]), np.sin(q[..., i])
        ca, sa = np.cos(alpha[i]), np.sin(alpha[i])
        A = np.zeros(q.shape[:-1] + (4, 4))
        A[..., 0, 0], A[..., 0, 1], A[..., 0, 2], A[..., 0, 3] = c, -s * ca, s * sa, a[i] * c
        A[..., 1, 0], A[..., 1, 1], A[..., 1, 2], A[..., 1, 3] = s, c * ca, -c * sa, a[i] * s
        A[..., 2, 1], A[..., 2, 2], A[..., 2, 3], A[..., 3, 3] = sa, ca, d[i], 1.0
        T = T @ A
    return T


class Arm:
    """FK/IK of one model's arm, with the TCP offset applied (poses are TCP poses in the
    base frame, [x, y, z, rx, ry, rz] as URScript's)."""

    def __init__(self, model: Model, tcp_offset=(0.0,) * 6):
        self.model = model
        self.set_tcp(tcp_offset)

    def set_tcp(self, tcp_offset) -> None:
        self.tcp = np.asarray(tcp_offset, float).reshape(6).copy()
        self._T_tcp = K.pose_to_matrix(self.tcp)
        self._T_tcp_inv = np.linalg.inv(self._T_tcp)

    def fk_matrix(self, q) -> np.ndarray:
        return dh_fk(q, self.model.d, self.model.a) @ self._T_tcp

    def fk(self, q) -> np.ndarray:
        return K.matrix_to_pose(self.fk_matrix(q))

    def ik(self, pose, q_near):
        """Joints reaching the TCP pose nearest q_near, or None where it is out of reach.
        Damped least squares from q_near first (a servo step: two or three iterations, a
        fraction of the analytic solver's cost); for the UR5, where that does not converge,
        cbl_core's analytic nearest_ik (the branch nearest q_near)."""
        T_flange = K.pose_to_matrix(np.asarray(pose, float)) @ self._T_tcp_inv
        q_near = np.asarray(q_near, float)
        q = self._dls(T_flange, q_near)
        if q is None and self.model.name == "ur5":
            # nearest_ik already picks each joint's 2 pi representative nearest q_near
            q, ok = K.nearest_ik(T_flange, q_near)
            q = q if bool(ok) else None
        return q

    def _dls(self, T_goal, q0, iters=30, damping=1e-3):
        q = q0.copy()
        for _ in range(iters):
            Ts = dh_fk(q + np.vstack([np.zeros(6), 1e-6 * np.eye(6)]), self.model.d, self.model.a)
            err = _pose_error(T_goal, Ts[0])
            if np.linalg.norm(err[:3]) < 1e-7 and np.linalg.norm(err[3:]) < 1e-6:
                return q
            # the Jacobian's columns: finite differences; their tiny rotations need no log map
            dR = Ts[1:, :3, :3] @ Ts[0, :3, :3].T
            J = np.concatenate([(Ts[1:, :3, 3] - Ts[0, :3, 3]).T,
                                0.5 * np.stack([dR[:, 2, 1] - dR[:, 1, 2], dR[:, 0, 2] - dR[:, 2, 0],
                                                dR[:, 1, 0] - dR[:, 0, 1]])]) / 1e-6
            q = q + J.T @ np.linalg.solve(J @ J.T + damping ** 2 * np.eye(6), err)
        err = _pose_error(T_goal, dh_fk(q, self.model.d, self.model.a))
        return q if np.linalg.norm(err[:3]) < 1e-5 and np.linalg.norm(err[3:]) < 1e-4 else None

    def reach(self) -> float:
        """A generous bound of the TCP's distance from the shoulder (m)."""
        m = self.model
        return abs(m.a[1]) + abs(m.a[2]) + m.d[3] + m.d[4] + m.d[5] + float(np.linalg.norm(self.tcp[:3]))


def _pose_error(T_goal, T):
    """6-vector: position error and rotation error (axis-angle of R_goal R^T), base frame."""
    dp = T_goal[:3, 3] - T[:3, 3]
    dr = K.matrix_to_axis_angle(T_goal[:3, :3] @ T[:3, :3].T)
    return np.concatenate([dp, dr])
