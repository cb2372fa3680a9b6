"""UR5 (CB-series) forward and closed-form inverse kinematics, pure numpy, vectorised.

Standard DH parameters of ros-industrial `ur_description`; per joint
T_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i). The base frame is the UR controller's base
frame (the DH base, what `getActualTCPPose` reports); the flange is `tool0` (no TCP
offset). Poses are [x, y, z, rx, ry, rz] with a rotation vector, as in URScript.

IK follows Hawkins' / Kelsey's analytic derivation. It returns all 8 branches, each joint
wrapped to (-pi, pi]; `BRANCHES[i]` labels `IKResult.q[..., i, :]`. All functions take
arbitrary leading batch dimensions and compute in float64.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

DH_D = np.array([0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823])
DH_A = np.array([0.0, -0.425, -0.39225, 0.0, 0.0, 0.0])
DH_ALPHA = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])
JOINT_NAMES = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint",
               "wrist_1_joint", "wrist_2_joint", "wrist_3_joint")
JOINT_UPPER = np.array([2 * np.pi, 2 * np.pi, np.pi, 2 * np.pi, 2 * np.pi, 2 * np.pi])
JOINT_LOWER = -JOINT_UPPER
JOINT_VELOCITY_LIMIT = np.full(6, np.pi)  # rad/s (180 deg/s)
JOINT_EFFORT_LIMIT = np.array([150.0, 150.0, 150.0, 28.0, 28.0, 28.0])  # N m
for _c in (DH_D, DH_A, DH_ALPHA, JOINT_UPPER, JOINT_LOWER, JOINT_VELOCITY_LIMIT,
           JOINT_EFFORT_LIMIT):
    _c.flags.writeable = False  # shared module constants: nobody may mutate them in place

# Branch index i = 4*s + 2*e + w; each bit is 0 for the "+" root of its closed-form choice:
#   s: q1 = psi + pi/2 + acos(d4/r) ("left", contains q = 0) or ... - acos ("right")
#   e: q3 = +acos(c3) ("up", q3 >= 0) or -acos(c3) ("down")
#   w: q5 = +acos(c5) ("noflip", q5 >= 0) or -acos(c5) ("flip")
# These are sign conventions of the formulas, not a geometric up/down in the world.
BRANCHES = [(s, e, w) for s in ("left", "right") for e in ("up", "down")
            for w in ("noflip", "flip")]

POS_TOL = 1e-6  # m, FK-reproduction tolerance for IK validity
ROT_TOL = 1e-6  # rad
_DOMAIN_TOL = 1e-9  # acos arguments this far outside [-1, 1] are rounding, not unreachable
_SINGULAR_S5 = 1e-7  # |sin q5| below this: wrist singularity, q6 free (error <= ~1e-7)


class IKResult(NamedTuple):
    q: np.ndarray      # (..., 8, 6) joint angles, wrapped to (-pi, pi]
    valid: np.ndarray  # (..., 8) bool: finite and FK reproduces the pose


def wrap_angle(x):
    """Wrap to (-pi, pi]."""
    x = np.asarray(x, dtype=np.float64)
    y = np.pi - np.mod(np.pi - x, 2 * np.pi)
    # np.mod can round up to exactly 2*pi for tiny negative inputs, which would give -pi.
    return np.where(y <= -np.pi, y + 2 * np.pi, y)


# ----------------------------------------------------------------------------- rotations
# Joints with +-2pi limits may take the short way round; the elbow (+-pi) may not.
_WRAPS = JOINT_UPPER > np.pi + 1e-9


def joint_delta(q_to, q_from):
    """q_to - q_from, the short way round on the joints whose limits allow it."""
    d = np.asarray(q_to, dtype=np.float64) - np.asarray(q_from, dtype=np.float64)
    return np.where(_WRAPS, wrap_angle(d), d)


def _skew(v):
    z = np.zeros_like(v[..., 0])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1),
                     np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def axis_angle_to_matrix(rv):
    """Rotation vector (..., 3) -> rotation matrix (..., 3, 3) (Rodrigues)."""
    rv = np.asarray(rv, dtype=np.float64)
    th = np.linalg.norm(rv, axis=-1)[..., None, None]
    small = th < 1e-4
    ts = np.where(small, 1.0, th)
    # Written with K = skew(rv) (not unit), so the coefficients need small-angle series
    # instead of dividing 0/0; 2 sin^2(t/2) avoids the cancellation in 1 - cos t.
    a = np.where(small, 1.0 - th ** 2 / 6.0, np.sin(ts) / ts)
    b = np.where(small, 0.5 - th ** 2 / 24.0, 2.0 * np.sin(ts / 2) ** 2 / ts ** 2)
    k = _skew(rv)
    return np.eye(3) + a * k + b * (k @ k)


SCALAR_BATCH = 8  # up to this many matrices, one at a time in plain floats (below)


def matrix_to_axis_angle(R):
    """Rotation matrix (..., 3, 3) -> rotation vector (..., 3), angle in [0, pi].

    At exactly pi the sign of the axis is arbitrary (both vectors are the same rotation).
    A few matrices (the servo loops' 125 Hz conversions) go through `_axis_angle_one`: the
    array form's twenty-odd numpy calls cost 0.3 ms whatever the batch, and took a fifth
    of the emulator's period.
    """
    R = np.asarray(R, dtype=np.float64)
    if R.ndim >= 2 and R.shape[-2:] == (3, 3) and int(np.prod(R.shape[:-2])) <= SCALAR_BATCH:
        flat = R.reshape(-1, 3, 3)
        return np.array([_axis_angle_one(m) for m in flat]).reshape(R.shape[:-2] + (3,))
    v = 0.5 * np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                        R[..., 1, 0] - R[..., 0, 1]], -1)            # = sin(th) * n
    c = np.clip(0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0), -1.0, 1.0)
    s = np.linalg.norm(v, axis=-1)
    th = np.arctan2(s, c)  # atan2 keeps full precision near both 0 and pi, unlike acos
    with np.errstate(invalid="ignore", divide="ignore"):
        # th/sin(th) is well conditioned up to ~2pi/3; series below 1e-4 avoids 0/0.
        f = np.where(th < 1e-4, 1.0 + th ** 2 / 6.0, th / np.where(s > 0, s, 1.0))
        rv_small = v * f[..., None]
        # Near pi, sin(th) -> 0 destroys the axis in v, but the symmetric part is
        # (1 - c) n n^T: read n off its column with the largest diagonal (best conditioned).
        B = 0.5 * (R + np.swapaxes(R, -1, -2)) - c[..., None, None] * np.eye(3)
        diag = np.diagonal(B, axis1=-2, axis2=-1)
        k = np.argmax(diag, axis=-1)
        col = np.take_along_axis(B, k[..., None, None], axis=-1)[..., 0]
        bkk = np.take_along_axis(diag, k[..., None], axis=-1)
        n = col / np.sqrt(np.maximum(bkk * (1.0 - c[..., None]), 1e-300))
        # The column gives n up to sign; the (small) antisymmetric part fixes it.
        n = np.where(np.sum(n * v, axis=-1, keepdims=True) < 0, -n, n)
        rv_large = n * th[..., None]
    return np.where((c < -0.5)[..., None], rv_large, rv_small)


def _axis_angle_one(R: np.ndarray) -> list:
    """`matrix_to_axis_angle` of one matrix, the same steps in Python floats."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()
    v = [0.5 * (r21 - r12), 0.5 * (r02 - r20), 0.5 * (r10 - r01)]
    c = min(1.0, max(-1.0, 0.5 * (r00 + r11 + r22 - 1.0)))
    s = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    th = math.atan2(s, c)
    if c >= -0.5:
        f = 1.0 + th * th / 6.0 if th < 1e-4 else th / (s if s > 0 else 1.0)
        return [x * f for x in v]
    B = [[0.5 * (R[i, j] + R[j, i]) - (c if i == j else 0.0) for j in range(3)] for i in range(3)]
    k = max(range(3), key=lambda i: B[i][i])
    scale = math.sqrt(max(B[k][k] * (1.0 - c), 1e-300))
    n = [B[i][k] / scale for i in range(3)]
    if n[0] * v[0] + n[1] * v[1] + n[2] * v[2] < 0:
        n = [-x for x in n]
    return [x * th for x in n]


def pose_to_matrix(pose):
    """[x, y, z, rx, ry, rz] (..., 6) -> homogeneous transform (..., 4, 4)."""
    pose = np.asarray(pose, dtype=np.float64)
    T = np.zeros(pose.shape[:-1] + (4, 4))
    T[..., :3, :3] = axis_angle_to_matrix(pose[..., 3:])
    T[..., :3, 3] = pose[..., :3]
    T[..., 3, 3] = 1.0
    return T


def matrix_to_pose(T):
    """Homogeneous transform (..., 4, 4) -> [x, y, z, rx, ry, rz] (..., 6)."""
    T = np.asarray(T, dtype=np.float64)
    return np.concatenate([T[..., :3, 3], matrix_to_axis_angle(T[..., :3, :3])], -1)


def _as_matrix(x):
    x = np.asarray(x, dtype=np.float64)
    if x.shape[-2:] == (4, 4):
        return x
    if x.shape[-1] == 6:
        return pose_to_matrix(x)
    raise ValueError(f"expected (..., 6) poses or (..., 4, 4) matrices, got {x.shape}")


def _angle_from_fro(fro):
    # ||R1 - R2||_F = 2 sqrt(2) sin(th/2): unlike acos of the trace this stays accurate at
    # tiny angles, which is exactly the regime of the 1e-6 rad validity test.
    return 2.0 * np.arcsin(np.clip(fro / (2.0 * np.sqrt(2.0)), 0.0, 1.0))


def interpolate_poses(p1, p2, w):
    """Poses (..., 6) the fraction w (...) of the way from p1 to p2: position linearly,
    rotation along the geodesic (the relative rotation's axis, w of its angle)."""
    p1, p2 = np.asarray(p1, float), np.asarray(p2, float)
    w = np.asarray(w, float)[..., None]
    R1 = axis_angle_to_matrix(p1[..., 3:])
    rel = matrix_to_axis_angle(np.swapaxes(R1, -1, -2) @ axis_angle_to_matrix(p2[..., 3:]))
    rot = matrix_to_axis_angle(R1 @ axis_angle_to_matrix(rel * w))
    return np.concatenate([p1[..., :3] + w * (p2[..., :3] - p1[..., :3]), rot], -1)


def pose_distance(p1, p2):
    """(position error [m], rotation angle error [rad]) between poses or matrices."""
    T1, T2 = _as_matrix(p1), _as_matrix(p2)
    dp = np.linalg.norm(T1[..., :3, 3] - T2[..., :3, 3], axis=-1)
    return dp, _angle_from_fro(np.linalg.norm(T1[..., :3, :3] - T2[..., :3, :3], axis=(-2, -1)))


# ------------------------------------------------------------------------- forward kinematics
# Frames are handled as column tuples (X, Y, Z, P) of (..., 3) arrays: right-multiplying by
# a DH factor is then a few elementwise ops, ~5x faster than batched 4x4 matmuls in numpy.
_CA, _SA = np.cos(DH_ALPHA), np.sin(DH_ALPHA)


def _post_dh(F, c, s, i):
    """F @ T_i, with c, s = cos q_i, sin q_i shaped (..., 1)."""
    X, Y, Z, P = F
    X, Y = c * X + s * Y, c * Y - s * X                # Rz(q)
    P = P + DH_D[i] * Z + DH_A[i] * X                  # Tz(d) Tx(a)
    return X, _CA[i] * Y + _SA[i] * Z, _CA[i] * Z - _SA[i] * Y, P   # Rx(alpha)


def _post_dh_inv(F, c, s, i):
    """F @ inv(T_i) = F @ Rx(-alpha) Tx(-a) Tz(-d) Rz(-q)."""
    X, Y, Z, P = F
    Y, Z = _CA[i] * Y - _SA[i] * Z, _CA[i] * Z + _SA[i] * Y
    P = P - DH_A[i] * X - DH_D[i] * Z
    return c * X - s * Y, s * X + c * Y, Z, P


def _identity(shape):
    e = np.eye(3)
    return tuple(np.broadcast_to(v, shape + (3,)) for v in (e[0], e[1], e[2], np.zeros(3)))


def _to_matrix(F):
    top = np.stack(F, -1)                              # (..., 3, 4)
    bottom = np.broadcast_to([0.0, 0.0, 0.0, 1.0], top.shape[:-2] + (1, 4))
    return np.concatenate([top, bottom], -2)


def _fk_frames(q):
    q = np.asarray(q, dtype=np.float64)
    c, s = np.cos(q)[..., None], np.sin(q)[..., None]
    F = _identity(q.shape[:-1])
    frames = [F]
    for i in range(6):
        F = _post_dh(F, c[..., i, :], s[..., i, :], i)
        frames.append(F)
    return frames


def fk_all_frames(q):
    """q (..., 6) -> (..., 7, 4, 4): base (identity) then frame i = T_1 ... T_i."""
    return np.stack([_to_matrix(F) for F in _fk_frames(q)], axis=-3)


def fk_matrix(q):
    """q (..., 6) -> tool0 transform (..., 4, 4) in the base frame."""
    return _to_matrix(_fk_frames(q)[-1])


def fk(q):
    """q (..., 6) -> tool0 pose [x, y, z, rx, ry, rz] (..., 6) in the base frame."""
    return matrix_to_pose(fk_matrix(q))


# ------------------------------------------------------------------------- inverse kinematics
def _acos(x):
    # Rounding can push a boundary-reachable argument just past +-1; only clip that much,
    # so genuinely unreachable targets become NaN (and invalid), not a wrong "solution".
    x = np.where(np.abs(x) <= 1.0 + _DOMAIN_TOL, np.clip(x, -1.0, 1.0), np.nan)
    return np.arccos(x)


def ik(pose_or_matrix, q_ref=None):
    """All 8 closed-form IK branches for tool0 poses (..., 6) or matrices (..., 4, 4).

    Returns IKResult(q (..., 8, 6) wrapped to (-pi, pi], valid (..., 8)). At a wrist
    singularity (|sin q5| ~ 0) q6 is free: it is set to q_ref[..., 5] if given, else 0,
    and q4 absorbs the rest. Never raises or warns for unreachable or NaN input.
    """
    with np.errstate(all="ignore"):
        T = _as_matrix(pose_or_matrix)
        batch = T.shape[:-2]
        Tm = T.reshape(-1, 4, 4)
        n = Tm.shape[0]
        q6_ref = np.zeros(n) if q_ref is None else np.broadcast_to(
            np.asarray(q_ref, dtype=np.float64), batch + (6,)).reshape(-1, 6)[:, 5]
        d4, d6 = DH_D[3], DH_D[5]
        a2, a3 = DH_A[1], DH_A[2]
        X, Y, p06 = Tm[:, :3, 0], Tm[:, :3, 1], Tm[:, :3, 3]
        p05 = p06 - d6 * Tm[:, :3, 2]  # wrist centre: joints 2-4 keep it at d4 off plane
        psi = np.arctan2(p05[:, 1], p05[:, 0])
        phi = _acos(d4 / np.hypot(p05[:, 0], p05[:, 1]))
        q = np.full((n, 8, 6), np.nan)
        for s, sgn1 in enumerate((1.0, -1.0)):
            q1 = psi + sgn1 * phi + np.pi / 2
            s1, c1 = np.sin(q1), np.cos(q1)
            # Projection on joint 2's axis (s1, -c1, 0) is d4 + d6 cos q5.
            acos5 = _acos((p06[:, 0] * s1 - p06[:, 1] * c1 - d4) / d6)
            for w, sgn5 in enumerate((1.0, -1.0)):
                q5 = sgn5 * acos5
                # acos near +-1 is only sqrt(eps) accurate, so a true q5 = 0 or pi comes out
                # ~1e-8 off; snap it, so the singular case is exact and q6 is really free.
                sing = np.abs(np.sin(q5)) < _SINGULAR_S5
                q5 = np.where(sing, np.pi * np.round(q5 / np.pi), q5)
                s5 = np.where(sing, 0.0, np.sin(q5))
                # Joint-2 axis seen from tool0 is (s5 c6, -s5 s6, c5); sign(s5) instead of
                # dividing by s5 gives the same angle without amplifying magnitudes.
                sg = np.where(s5 < 0, -1.0, 1.0)
                q6 = np.arctan2(sg * (-Y[:, 0] * s1 + Y[:, 1] * c1),
                                sg * (X[:, 0] * s1 - X[:, 1] * c1))
                q6 = np.where(sing, q6_ref, q6)
                # T14 = inv(T1) T inv(T6) inv(T5) = T2 T3 Rz(q4) Tz(d4) Rx(pi/2): a planar
                # 2R arm in frame 1's xy plane plus the summed angle q2 + q3 + q4.
                F = _post_dh(_identity((n,)), c1[:, None], s1[:, None], 0)
                Rt = np.stack(F[:3], -2)               # rows = R01^T
                F = tuple(np.einsum("nij,nj->ni", Rt, v) for v in
                          (X, Y, Tm[:, :3, 2], p06 - F[3]))
                c6, s6 = np.cos(q6)[:, None], np.sin(q6)[:, None]
                F = _post_dh_inv(F, c6, s6, 5)
                F = _post_dh_inv(F, np.cos(q5)[:, None], s5[:, None], 4)
                px, py = F[3][:, 0], F[3][:, 1]
                acos3 = _acos((px ** 2 + py ** 2 - a2 ** 2 - a3 ** 2) / (2 * a2 * a3))
                q234 = np.arctan2(F[0][:, 1], F[0][:, 0])
                for e, sgn3 in enumerate((1.0, -1.0)):
                    q3 = sgn3 * acos3
                    q2 = np.arctan2(py, px) - np.arctan2(a3 * np.sin(q3), a2 + a3 * np.cos(q3))
                    q[:, 4 * s + 2 * e + w] = np.stack([q1, q2, q3, q234 - q2 - q3, q5, q6], -1)
        q = wrap_angle(q)
        X6, Y6, Z6, P6 = _fk_frames(q)[-1]
        dp = np.linalg.norm(P6 - p06[:, None], axis=-1)
        fro = np.sqrt(sum(np.sum((A - B[:, None]) ** 2, -1) for A, B in
                          ((X6, X), (Y6, Y), (Z6, Tm[:, :3, 2]))))
        dr = _angle_from_fro(fro)
        valid = np.all(np.isfinite(q), -1) & (dp <= POS_TOL) & (dr <= ROT_TOL)
        return IKResult(q.reshape(batch + (8, 6)), valid.reshape(batch + (8,)))


def branch_of(q):
    """(...,) int: the index into BRANCHES of the closed-form IK branch that configuration
    q (..., 6) lies on (the inverse of picking `ik(fk(q)).q[..., i, :]`). A change of it
    between consecutive joint targets is an IK branch switch: the arm passes through (or
    jumps across) a shoulder, elbow or wrist singularity."""
    q = np.asarray(q, dtype=np.float64)
    _, _, Z6, P6 = _fk_frames(q)[-1]
    p05 = P6 - DH_D[5] * Z6
    psi = np.arctan2(p05[..., 1], p05[..., 0])
    s = wrap_angle(q[..., 0] - np.pi / 2 - psi) < 0
    e = wrap_angle(q[..., 2]) < 0
    w = wrap_angle(q[..., 4]) < 0
    return 4 * s.astype(int) + 2 * e.astype(int) + w.astype(int)


def within_limits(q, lower=JOINT_LOWER, upper=JOINT_UPPER):
    """(...,) bool: every joint of q (..., 6) inside [lower, upper]."""
    q = np.asarray(q, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return np.all((q >= lower) & (q <= upper), axis=-1)


def ik_within_limits(pose_or_matrix, q_ref=None, lower=JOINT_LOWER, upper=JOINT_UPPER):
    """`ik`, with `valid` also requiring every joint inside the limits.

    The returned angles stay the (-pi, pi] representatives: with the UR5's +-2pi limits
    (elbow +-pi) they are always admissible, so this mainly keeps limits in one place;
    `nearest_ik` picks among the +-2pi representatives.
    """
    res = ik(pose_or_matrix, q_ref)
    return IKResult(res.q, res.valid & within_limits(res.q, lower, upper))


def ik_solutions(pose_or_matrix, q_ref=None):
    """Valid in-limit solutions of one pose as a list of (6,) arrays, duplicates merged.

    Two solutions are duplicates when their wrapped joint difference has L-inf < 1e-9
    (e.g. both wrist branches at q5 = 0, or both shoulder branches at r = d4).
    """
    res = ik_within_limits(pose_or_matrix, q_ref)
    if res.q.shape != (8, 6):
        raise ValueError("ik_solutions takes a single pose")
    out = []
    for qi in res.q[res.valid]:
        if all(np.max(np.abs(wrap_angle(qi - o))) >= 1e-9 for o in out):
            out.append(qi)
    return out


def nearest_ik(pose_or_matrix, q_current, norm="linf", lower=JOINT_LOWER, upper=JOINT_UPPER):
    """Valid in-limit IK solution nearest to q_current, per pose.

    Each candidate joint angle is replaced by its representative theta + 2 pi k closest to
    q_current that stays within the limits, so no spurious 2 pi jumps are commanded. The
    distance is L-inf by default (with equal joint speed limits it is the move's duration),
    or "l2". Returns (q_best (..., 6) in that shifted form, ok (...)); q_best is NaN where
    no solution exists.
    """
    if norm not in ("linf", "l2"):
        raise ValueError(f"norm must be 'linf' or 'l2', got {norm!r}")
    T = _as_matrix(pose_or_matrix)
    q_current = np.asarray(q_current, dtype=np.float64)
    batch = np.broadcast_shapes(T.shape[:-2], q_current.shape[:-1])  # either may be single
    q_current = np.broadcast_to(q_current, batch + (6,))
    res = ik(np.broadcast_to(T, batch + (4, 4)), q_current)
    qc = q_current[..., None, :]
    with np.errstate(invalid="ignore"):
        # Wrapped angles lie in (-pi, pi]; k in -2..2 covers any limits within +-5 pi.
        k = np.arange(-2, 3) * 2 * np.pi
        cand = res.q[..., None] + k                                  # (..., 8, 6, 5)
        inside = (cand >= np.asarray(lower)[:, None]) & (cand <= np.asarray(upper)[:, None])
        gap = np.where(inside, np.abs(cand - qc[..., None]), np.inf)
        j = np.argmin(gap, axis=-1)
        qs = np.take_along_axis(cand, j[..., None], -1)[..., 0]     # (..., 8, 6)
        jd = np.take_along_axis(gap, j[..., None], -1)[..., 0]
        ok8 = res.valid & np.all(np.isfinite(jd), -1)
        dist = np.max(jd, -1) if norm == "linf" else np.sqrt(np.sum(jd ** 2, -1))
        dist = np.where(ok8, dist, np.inf)
        b = np.argmin(dist, axis=-1)
        q_best = np.take_along_axis(qs, b[..., None, None], -2)[..., 0, :]
        ok = np.any(ok8, -1)
        return np.where(ok[..., None], q_best, np.nan), ok
