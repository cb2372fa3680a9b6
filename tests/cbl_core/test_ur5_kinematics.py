"""Tests for cbl_core.ur5_kinematics: FK values, IK properties, pose helpers, limits."""
import warnings

import numpy as np
import pytest

from cbl_core import ur5_kinematics as kin

TWO_PI = 2 * np.pi


def _ref_dh(q, d, a, alpha):
    """Naive single-matrix DH, independent of the module's fast column implementation."""
    ct, st, ca, sa = np.cos(q), np.sin(q), np.cos(alpha), np.sin(alpha)
    return np.array([[ct, -st * ca, st * sa, a * ct],
                     [st, ct * ca, -ct * sa, a * st],
                     [0, sa, ca, d],
                     [0, 0, 0, 1.0]])


def _ref_fk(q):
    T = np.eye(4)
    for i in range(6):
        T = T @ _ref_dh(q[i], kin.DH_D[i], kin.DH_A[i], kin.DH_ALPHA[i])
    return T


def _random_q(rng, n, limits=False):
    if limits:
        return rng.uniform(kin.JOINT_LOWER, kin.JOINT_UPPER, (n, 6))
    return rng.uniform(-np.pi, np.pi, (n, 6))


def _angdiff(a, b):
    return np.abs(kin.wrap_angle(a - b))


# --------------------------------------------------------------------------- constants / FK
def test_constants():
    assert kin.JOINT_NAMES[0] == "shoulder_pan_joint" and len(kin.JOINT_NAMES) == 6
    np.testing.assert_allclose(kin.JOINT_UPPER, [TWO_PI] * 2 + [np.pi] + [TWO_PI] * 3)
    np.testing.assert_allclose(kin.JOINT_LOWER, -kin.JOINT_UPPER)
    np.testing.assert_allclose(kin.JOINT_VELOCITY_LIMIT, np.deg2rad(180.0))
    np.testing.assert_allclose(kin.JOINT_EFFORT_LIMIT, [150, 150, 150, 28, 28, 28])
    assert len(kin.BRANCHES) == 8 and len(set(kin.BRANCHES)) == 8
    assert kin.BRANCHES[0] == ("left", "up", "noflip")
    assert kin.BRANCHES[7] == ("right", "down", "flip")


def test_fk_zero_pose():
    T = kin.fk_matrix(np.zeros(6))
    d, a = kin.DH_D, kin.DH_A
    np.testing.assert_allclose(T[:3, 3], [a[1] + a[2], -(d[3] + d[5]), d[0] - d[4]], atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [-0.81725, -0.19145, -0.005491], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3], [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)
    np.testing.assert_allclose(kin.fk(np.zeros(6)),
                               [-0.81725, -0.19145, -0.005491, np.pi / 2, 0, 0], atol=1e-12)


def test_fk_matches_naive_dh_and_frames():
    rng = np.random.default_rng(1)
    q = _random_q(rng, 50, limits=True)
    T = kin.fk_matrix(q)
    frames = kin.fk_all_frames(q.reshape(5, 10, 6))
    assert T.shape == (50, 4, 4) and frames.shape == (5, 10, 7, 4, 4)
    frames = frames.reshape(50, 7, 4, 4)
    for j in range(50):
        np.testing.assert_allclose(T[j], _ref_fk(q[j]), atol=1e-12)
        np.testing.assert_allclose(frames[j, 0], np.eye(4), atol=0)
        for i in range(6):
            np.testing.assert_allclose(
                frames[j, i + 1],
                frames[j, i] @ _ref_dh(q[j, i], kin.DH_D[i], kin.DH_A[i], kin.DH_ALPHA[i]),
                atol=1e-12)
    np.testing.assert_allclose(frames[:, -1], T, atol=1e-14)
    assert T.dtype == np.float64 and kin.fk(q.tolist()).shape == (50, 6)


# --------------------------------------------------------------------------- rotations
def _check_rot(R):
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


def test_axis_angle_round_trip_random():
    rng = np.random.default_rng(2)
    axis = rng.normal(size=(5000, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    rv = axis * rng.uniform(0, np.pi - 1e-3, (5000, 1))
    R = kin.axis_angle_to_matrix(rv)
    _check_rot(R)
    np.testing.assert_allclose(kin.matrix_to_axis_angle(R), rv, atol=1e-12)
    # Rotation vectors beyond pi come back as the equivalent one with angle <= pi.
    rv_big = axis * rng.uniform(np.pi, TWO_PI, (5000, 1))
    back = kin.matrix_to_axis_angle(kin.axis_angle_to_matrix(rv_big))
    assert np.all(np.linalg.norm(back, axis=-1) <= np.pi + 1e-12)
    np.testing.assert_allclose(kin.axis_angle_to_matrix(back), kin.axis_angle_to_matrix(rv_big),
                               atol=1e-12)


@pytest.mark.parametrize("angle", [0.0, 1e-15, 1e-12, 1e-8, 1e-5, 1e-4, 2e-4, 0.3])
def test_axis_angle_near_zero(angle):
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    rv = axis * angle
    R = kin.axis_angle_to_matrix(rv)
    _check_rot(R)
    np.testing.assert_allclose(kin.matrix_to_axis_angle(R), rv, atol=1e-15, rtol=1e-10)


def test_axis_angle_at_and_near_pi():
    rng = np.random.default_rng(3)
    axes = np.concatenate([np.eye(3), -np.eye(3), [[1, 1, 0], [0, -1, 1], [1, 1, 1]],
                           rng.normal(size=(500, 3))])
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    for angle in (np.pi, np.pi - 1e-12, np.pi - 1e-9, np.pi - 1e-6, np.pi - 1e-3, 2.2):
        rv = axes * angle
        R = kin.axis_angle_to_matrix(rv)
        _check_rot(R)
        back = kin.matrix_to_axis_angle(R)
        assert np.all(np.isfinite(back))
        np.testing.assert_allclose(np.linalg.norm(back, axis=-1), angle, atol=1e-9)
        np.testing.assert_allclose(kin.axis_angle_to_matrix(back), R, atol=1e-12)
        if angle == np.pi:  # the axis sign is free at exactly pi
            sign = np.sign(np.sum(back * rv, axis=-1, keepdims=True))
            np.testing.assert_allclose(back * sign, rv, atol=1e-12)
        elif angle < np.pi - 1e-7:
            np.testing.assert_allclose(back, rv, atol=1e-9)


def test_pose_matrix_round_trip_and_distance():
    rng = np.random.default_rng(4)
    pose = kin.fk(_random_q(rng, 1000))
    T = kin.pose_to_matrix(pose)
    np.testing.assert_allclose(kin.pose_to_matrix(kin.matrix_to_pose(T)), T, atol=1e-12)
    dp, dr = kin.pose_distance(pose, T)
    assert dp.shape == (1000,) and np.all(dp < 1e-12) and np.all(dr < 1e-7)
    moved = pose.copy()
    moved[:, 0] += 0.1
    rot = np.zeros(6)
    rot[5] = 0.25
    T2 = T @ kin.pose_to_matrix(rot)
    dp, dr = kin.pose_distance(moved, T2)
    np.testing.assert_allclose(dp, np.linalg.norm(moved[:, :3] - T[:, :3, 3], axis=-1))
    np.testing.assert_allclose(dr, 0.25, atol=1e-12)


# --------------------------------------------------------------------------- IK
@pytest.fixture(scope="module")
def random_ik():
    rng = np.random.default_rng(5)
    q = _random_q(rng, 5000, limits=True)
    T = kin.fk_matrix(q)
    return q, T, kin.ik(T)


def test_ik_reproduces_pose(random_ik):
    q, T, res = random_ik
    assert res.q.shape == (5000, 8, 6) and res.valid.shape == (5000, 8)
    assert res.q.dtype == np.float64 and res.valid.dtype == bool
    sol = res.q[res.valid]
    assert np.all((sol > -np.pi) & (sol <= np.pi))
    Tb = np.broadcast_to(T[:, None], res.q.shape[:-1] + (4, 4))[res.valid]
    dp, dr = kin.pose_distance(kin.fk_matrix(sol), Tb)
    assert dp.max() < 1e-6 and dr.max() < 1e-6
    # Independently of the module's own FK: the naive DH chain agrees too.
    for qs, Ts in zip(sol[:200], Tb[:200]):
        np.testing.assert_allclose(_ref_fk(qs), Ts, atol=1e-6)


def test_ik_contains_original(random_ik):
    q, _, res = random_ik
    err = np.where(res.valid, _angdiff(res.q, q[:, None]).max(-1), np.inf).min(-1)
    assert err.max() < 1e-6


def test_ik_branches_all_exercised_and_labelled(random_ik):
    _, _, res = random_ik
    frac = res.valid.mean(0)
    assert np.all(frac > 0.6), frac  # ~0.89 each for uniform q
    for i, (_, elbow, wrist) in enumerate(kin.BRANCHES):
        qi = res.q[res.valid[:, i], i]
        assert np.all(qi[:, 2] >= 0) if elbow == "up" else np.all(qi[:, 2] <= 0)
        assert np.all(qi[:, 4] >= 0) if wrist == "noflip" else np.all(qi[:, 4] <= 0)


def test_branch_of_names_the_ik_branch_each_solution_came_from(random_ik):
    _, _, res = random_ik
    labels = kin.branch_of(res.q)  # (N, 8): each solution's own branch
    # Away from the singularities (where two branches meet) every solution i is labelled i.
    far = res.valid & (np.abs(np.sin(res.q[..., 2])) > 1e-3) & (np.abs(np.sin(res.q[..., 4])) > 1e-3)
    assert far.sum() > 1000
    np.testing.assert_array_equal(labels[far], np.broadcast_to(np.arange(8), labels.shape)[far])
    assert kin.branch_of(np.zeros(6)) in (0, 1, 2, 3)  # "left", as the ik of fk(0) says


def test_ik_zero_configuration_is_left():
    res = kin.ik(kin.fk(np.zeros(6)))
    hit = res.valid & (np.abs(res.q).max(-1) < 1e-9)
    assert any(hit[i] for i, b in enumerate(kin.BRANCHES) if b[0] == "left")


def test_ik_pose_and_matrix_input_and_batch_shapes():
    rng = np.random.default_rng(6)
    q = _random_q(rng, 60).reshape(3, 4, 5, 6)
    pose = kin.fk(q)
    r1, r2 = kin.ik(pose), kin.ik(kin.pose_to_matrix(pose))
    assert r1.q.shape == (3, 4, 5, 8, 6) and r1.valid.shape == (3, 4, 5, 8)
    np.testing.assert_array_equal(r1.valid, r2.valid)
    np.testing.assert_allclose(r1.q[r1.valid], r2.q[r2.valid], atol=1e-9)
    single = kin.ik(pose[1, 2, 3])
    np.testing.assert_allclose(single.q, r1.q[1, 2, 3], atol=1e-12)
    np.testing.assert_array_equal(single.valid, r1.valid[1, 2, 3])
    with pytest.raises(ValueError):
        kin.ik(np.zeros(5))


def test_ik_unreachable_and_nan_are_quiet():
    good = kin.fk(np.array([0.1, -1.2, 1.0, -0.4, 0.7, 0.2]))
    far = good.copy()
    far[0] = 5.0
    poses = np.stack([far, np.full(6, np.nan), good, [0, 0, 0, np.nan, 0, 0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = kin.ik(poses)
        assert not res.valid[[0, 1, 3]].any() and res.valid[2].any()
        assert kin.ik_solutions(far) == [] and kin.ik_solutions(np.full(6, np.nan)) == []
        qb, ok = kin.nearest_ik(poses, np.zeros(6))
        np.testing.assert_array_equal(ok, [False, False, True, False])
        assert np.all(np.isnan(qb[~ok])) and np.all(np.isfinite(qb[ok]))
        kin.ik(np.full((4, 4), np.nan))


def test_ik_wrist_singularity():
    q = np.array([0.3, -1.0, 1.2, -0.5, 0.0, 0.7])  # q5 = 0: joints 4 and 6 aligned
    T = kin.fk_matrix(q)
    res = kin.ik(T)
    assert res.valid.any()
    assert np.all(np.isfinite(res.q[res.valid]))
    dp, dr = kin.pose_distance(kin.fk_matrix(res.q[res.valid]), T)
    assert dp.max() < 1e-6 and dr.max() < 1e-6
    # q6 is free there: with a reference it is kept, otherwise 0.
    ref = kin.ik(T, q_ref=q)
    hit = ref.valid & (_angdiff(ref.q, q).max(-1) < 1e-6)
    assert hit.any()
    sols = kin.ik_solutions(T)
    assert all(abs(s[5]) < 1e-12 for s in sols if abs(np.sin(s[4])) < 1e-6)
    # Both wrist branches coincide, so duplicates are merged.
    assert len(sols) < int(res.valid.sum())


def test_ik_solutions_and_limits():
    rng = np.random.default_rng(7)
    q = _random_q(rng, 1)[0]
    sols = kin.ik_solutions(kin.fk(q))
    res = kin.ik(kin.fk(q))
    assert 1 <= len(sols) == int(res.valid.sum()) <= 8
    assert min(_angdiff(s, q).max() for s in sols) < 1e-6
    lo = np.array([-np.pi, -np.pi, 0.0, -np.pi, -np.pi, -np.pi])
    lim = kin.ik_within_limits(kin.fk(q), lower=lo, upper=kin.JOINT_UPPER)
    np.testing.assert_array_equal(lim.valid, res.valid & (res.q[:, 2] >= 0))
    full = kin.ik_within_limits(kin.fk(q))
    np.testing.assert_array_equal(full.valid, res.valid)  # wrapped angles are always inside
    with pytest.raises(ValueError):
        kin.ik_solutions(np.zeros((2, 6)))


# --------------------------------------------------------------------------- nearest_ik
@pytest.mark.parametrize("norm", ["linf", "l2"])
def test_nearest_ik_returns_start(norm):
    rng = np.random.default_rng(8)
    q = _random_q(rng, 3000, limits=True)
    pose = kin.fk(q)
    q_cur = q + rng.uniform(-1e-3, 1e-3, q.shape)
    q_best, ok = kin.nearest_ik(pose, q_cur, norm=norm)
    assert q_best.shape == q.shape and ok.all()
    assert np.all(kin.within_limits(q_best))
    dp, dr = kin.pose_distance(kin.fk(q_best), pose)
    assert dp.max() < 1e-6 and dr.max() < 1e-6
    # Away from singularities (another branch within 1e-2) the start is the unique nearest,
    # and it comes back un-wrapped (e.g. 5 rad, not 5 - 2 pi).
    res = kin.ik(pose)
    d = np.where(res.valid, _angdiff(res.q, q[:, None]).max(-1), np.inf)
    second = np.sort(d, axis=-1)[:, 1]
    well = second > 1e-2
    assert well.mean() > 0.95
    np.testing.assert_allclose(q_best[well], q[well], atol=1e-6)
    assert np.abs(q_best - q).max() < 4e-3  # never a 2 pi jump


def test_nearest_ik_keeps_unwrapped_representatives():
    q = np.array([5.5, -4.0, 2.5, -5.0, 6.0, -6.1])
    q_best, ok = kin.nearest_ik(kin.fk(q), q)
    assert ok
    np.testing.assert_allclose(q_best, q, atol=1e-8)
    with pytest.raises(ValueError):
        kin.nearest_ik(kin.fk(q), q, norm="l1")
    # One pose against several current configurations broadcasts.
    q_many = np.stack([q, q + 1e-3, kin.wrap_angle(q)])
    q_best, ok = kin.nearest_ik(kin.fk(q), q_many)
    assert q_best.shape == (3, 6) and ok.all()
    np.testing.assert_allclose(q_best[:2], np.stack([q, q]), atol=1e-8)
    np.testing.assert_allclose(kin.wrap_angle(q_best[2]), kin.wrap_angle(q), atol=1e-8)


def test_ik_timing_smoke():
    rng = np.random.default_rng(9)
    T = kin.fk_matrix(_random_q(rng, 20000))
    res = kin.ik(T)
    assert res.valid.any(-1).all()


def test_interpolate_poses_ends_at_both_poses_and_halves_the_rotation():
    a = np.array([0.3, 0.1, 0.4, np.pi, 0.0, 0.0])
    b = np.array([0.5, -0.1, 0.2, 2.6, 0.3, 0.1])
    P = kin.interpolate_poses(np.stack([a, a, a]), np.stack([b, b, b]), np.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(P[0], a, atol=1e-9)
    np.testing.assert_allclose(kin.pose_to_matrix(P[2]), kin.pose_to_matrix(b), atol=1e-9)
    d_half, r_half = kin.pose_distance(a, P[1])
    d_all, r_all = kin.pose_distance(a, b)
    assert d_half == pytest.approx(d_all / 2) and r_half == pytest.approx(r_all / 2)


def test_axis_angle_of_a_few_matrices_matches_the_array_form():
    """The servo loops' path (up to SCALAR_BATCH matrices, in floats) against the array
    form, on random rotations, rotations near 0 and near pi, and exactly pi."""
    rng = np.random.default_rng(3)
    axes = rng.normal(size=(300, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(0, np.pi, 100), rng.uniform(0, 1e-4, 50), np.pi - rng.uniform(0, 1e-6, 100),
                             np.full(50, np.pi)])
    R = kin.axis_angle_to_matrix(axes * angles[:, None])
    big = kin.matrix_to_axis_angle(R)  # 300 matrices: the array form
    assert len(R) > kin.SCALAR_BATCH
    one = np.array([kin.matrix_to_axis_angle(m) for m in R])
    same = np.all(np.isclose(one, big, atol=1e-9), axis=1)
    flipped = np.all(np.isclose(one, -big, atol=1e-9), axis=1) & (angles > np.pi - 1e-6)  # the sign at pi is arbitrary
    assert np.all(same | flipped)
    np.testing.assert_allclose(kin.axis_angle_to_matrix(one), R, atol=1e-9)
    four = kin.matrix_to_axis_angle(R[:4].reshape(2, 2, 3, 3))
    assert four.shape == (2, 2, 3) and np.allclose(four.reshape(4, 3), big[:4], atol=1e-12)
