"""HAP, the Hausdorff approximation planner: pose set, task-space graph and subspaces
(the roadmap file, cache, constraint query, comparison, coverage and CLI are in
test_hap_roadmap.py).

Everything is built on a coarse grid (8 cm, four tool rolls: +50, +40, -40, -50 degrees) so
the module builds in a few seconds. The two roll groups are too far apart in the pose
metric to be neighbours, so the decomposition finds several subspaces.
"""
import subprocess
import sys

import numpy as np
import pytest

from cbl_core import ur5_kinematics as kin
from cbl_core.errors import CBLError
from cbl_core.ur5_model import PUSHER_LENGTH, PUSHER_RADIUS
from hap.build import HAPParams, build_roadmap
from hap.graph import WRIST_RADIUS
from hap.metric import pose_embedding, pose_metric
from hap_helpers import ARRAYS, PARAMS, fk_matches

pytestmark = pytest.mark.slow  # simulator episodes, demonstrations or training: not in make test-fast


# ----------------------------------------------------------------------------- purity
def test_hap_package_imports_no_task_or_simulator():
    code = ("import sys\n"
            "import hap, hap.metric, hap.pose_set, hap.graph, hap.subspaces, hap.roadmap, hap.build, "
            "hap.compare, hap.plot\n"
            "bad = sorted({m.split('.')[0] for m in sys.modules} & {'actors', 'mani_skill', 'sapien', 'gymnasium'})\n"
            "print(','.join(bad))\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "", f"hap imported {p.stdout.strip()}"


# ----------------------------------------------------------------------------- pose set
def test_pose_set_solutions_are_valid_and_complete(space, pose_set, model, rm):
    ps = pose_set
    assert len(ps.poses) > 100 and ps.grid_size == len(space.grid_poses())
    assert ps.ik_valid.any(1).all(), "a stored pose has no valid IK solution"
    q, poses = ps.ik_q[ps.ik_valid], np.repeat(ps.poses, ps.ik_valid.sum(1), 0)
    assert np.isfinite(q).all()
    assert fk_matches(q, poses).all()
    assert kin.within_limits(q).all()
    assert not model.in_collision(q, space.obstacles).any()
    assert np.isnan(ps.ik_q[~ps.ik_valid]).all()
    # Exactly the in-limit, collision-free IK solutions are valid; grid poses without
    # any are the ones dropped.
    grid = space.grid_poses()
    res = kin.ik_within_limits(grid)
    free = res.valid.copy()
    free[res.valid] = ~model.in_collision(res.q[res.valid], space.obstacles)
    keep = free.any(1)
    assert 0 < keep.sum() < len(grid)  # the coarse grid still has unreachable/colliding poses
    np.testing.assert_array_equal(ps.poses, grid[keep])
    np.testing.assert_array_equal(ps.ik_valid, free[keep])
    # The roadmap stores this pose set (the baseline poses).
    np.testing.assert_array_equal(rm.poses, ps.poses)
    np.testing.assert_array_equal(rm.ik_valid, ps.ik_valid)
    assert rm.meta["grid_poses"] == len(grid)


# ----------------------------------------------------------------------------- graph
def _segment_points(a, b, t):
    """Flange and tip positions at fraction t of the straight segment between poses a, b."""
    Ra, Rb = kin.axis_angle_to_matrix(a[:, 3:]), kin.axis_angle_to_matrix(b[:, 3:])
    rel = kin.matrix_to_axis_angle(np.swapaxes(Ra, -1, -2) @ Rb)
    flange = a[:, :3] + (b[:, :3] - a[:, :3]) * t
    R = Ra @ kin.axis_angle_to_matrix(rel * t)
    return flange, flange + R[:, :, 2] * PUSHER_LENGTH


def _box_clearance(points, boxes):
    return np.min([b.distance(points) for b in boxes], axis=0)


def test_graph_pairs_are_neighbours_with_free_segments(rm, pose_set, graph, space):
    pairs, (indptr, indices) = graph
    radius = rm.meta["params"]["radius"]
    assert radius == pytest.approx(1.5 * space.resolution)
    a, b = pose_set.poses[pairs[:, 0]], pose_set.poses[pairs[:, 1]]
    assert len(pairs) > 100
    assert np.all(pose_metric(a, b) <= radius + 1e-12)
    assert np.all(pairs[:, 0] != pairs[:, 1])
    # Every pair within the radius is in the graph unless one of the 5 segment samples
    # comes too close to an obstacle (the graph's documented rule).
    emb = pose_embedding(pose_set.poses)
    dist = np.linalg.norm(emb[:, None] - emb[None], axis=-1)
    i, j = np.nonzero(np.triu(dist <= radius - 1e-9, 1))
    ok = np.ones(len(i), bool)
    for t in np.linspace(0, 1, 7)[1:-1]:
        flange, tip = _segment_points(pose_set.poses[i], pose_set.poses[j], t)
        ok &= (_box_clearance(tip, space.obstacles) > PUSHER_RADIUS) & \
              (_box_clearance(flange, space.obstacles) > WRIST_RADIUS)
    assert not ok.all(), "no segment was rejected: the obstacle check is not exercised"
    in_graph = {tuple(sorted(p)) for p in pairs.tolist()}
    expected = {(int(x), int(y)) for x, y, k in zip(i, j, ok) if k}
    rejected = {(int(x), int(y)) for x, y, k in zip(i, j, ok) if not k}
    assert expected <= in_graph
    assert not (rejected & in_graph)


def test_graph_segments_do_not_cross_obstacles(pose_set, graph, space):
    """Spot check: densely sampled, no straight graph segment puts the tip or flange
    inside an obstacle."""
    pairs, _ = graph
    rng = np.random.default_rng(0)
    sample = pairs[rng.choice(len(pairs), size=min(400, len(pairs)), replace=False)]
    a, b = pose_set.poses[sample[:, 0]], pose_set.poses[sample[:, 1]]
    for t in np.linspace(0, 1, 41):
        flange, tip = _segment_points(a, b, t)
        assert np.all(_box_clearance(tip, space.obstacles) > 0)
        assert np.all(_box_clearance(flange, space.obstacles) > 0)


def test_graph_adjacency_is_symmetric(pose_set, graph):
    pairs, (indptr, indices) = graph
    m = len(pose_set.poses)
    assert len(indptr) == m + 1 and indptr[-1] == len(indices) == 2 * len(pairs)
    adj = {(i, int(j)) for i in range(m) for j in indices[indptr[i]:indptr[i + 1]]}
    assert adj == {(j, i) for i, j in adj}
    assert adj == {tuple(p) for p in pairs.tolist()} | {tuple(p) for p in pairs[:, ::-1].tolist()}
    assert all(i != j for i, j in adj)


# ----------------------------------------------------------------------------- subspaces
def test_locked_configurations_reach_their_poses_and_are_free(rm, space, model):
    locked = rm.subspace >= 0
    assert locked.any()
    q = rm.q[locked]
    assert fk_matches(q, rm.poses[locked]).all()
    assert kin.within_limits(q).all()
    assert not model.in_collision(q, space.obstacles).any()
    # Poses in no subspace carry their first valid solution.
    for i in np.flatnonzero(~locked):
        np.testing.assert_array_equal(rm.q[i], rm.ik_q[i, np.argmax(rm.ik_valid[i])])


def test_edges_join_close_configurations_of_one_subspace(rm, graph, space, model):
    eps = rm.meta["params"]["epsilon"]
    e = rm.edges
    assert len(e) > 100 and e.shape[1] == 2
    s0, s1 = rm.subspace[e[:, 0]], rm.subspace[e[:, 1]]
    assert np.all(s0 >= 0) and np.all(s0 == s1)
    assert np.all(np.abs(rm.q[e[:, 1]] - rm.q[e[:, 0]]).max(1) <= eps)  # plain difference
    pairs, _ = graph
    graph_pairs = {tuple(sorted(p)) for p in pairs.tolist()}
    assert {tuple(sorted(p)) for p in e.tolist()} <= graph_pairs
    # Spot check: the straight joint motion along an edge is collision-free.
    rng = np.random.default_rng(1)
    sample = e[rng.choice(len(e), size=min(300, len(e)), replace=False)]
    s = np.linspace(0, 1, 21)[:, None, None]
    qa, qb = rm.q[sample[:, 0]], rm.q[sample[:, 1]]
    path = (qa + (qb - qa) * s).reshape(-1, 6)
    assert not model.in_collision(path, space.obstacles).any()


def test_subspaces_are_numbered_by_size(rm):
    ids, counts = np.unique(rm.subspace[rm.subspace >= 0], return_counts=True)
    assert len(ids) >= 2, "the coarse space should decompose into several subspaces"
    assert len(ids) <= PARAMS.max_subspaces
    np.testing.assert_array_equal(ids, np.arange(len(ids)))
    assert rm.roadmap_subspace == 0
    assert np.all(np.diff(counts) <= 0)
    np.testing.assert_array_equal(rm.roadmap_mask, rm.subspace == 0)
    assert len(rm.meta["subspace_costs"]) == len(rm.meta["subspace_roots"]) == len(ids)
    info = rm.info()
    assert info["subspaces"] == len(ids)
    assert [info["coverage"][k]["poses"] for k in range(len(ids))] == counts.tolist()


def _trial_groups(growths):
    """Growth trials grouped by subspace (consecutive trials over the same available set)."""
    groups = []
    for rec in growths:
        if groups and np.array_equal(groups[-1][0]["available"], rec["available"]):
            groups[-1].append(rec)
        else:
            groups.append([rec])
    return groups


def test_decomposition_keeps_the_cheapest_growth(rm, growths):
    groups = _trial_groups(growths)
    n_sub = int(rm.subspace.max()) + 1
    assert len(groups) == n_sub
    available = np.ones(len(rm.poses), bool)
    kept_sets = []
    for group in groups:
        np.testing.assert_array_equal(group[0]["available"], available)
        costs = [r["g"].cost for r in group]
        assert len(set(r["g"].root for r in group)) <= PARAMS.roots
        for r in {r["g"].root for r in group}:  # every valid solution of each root is tried
            tried = sorted(x["g"].root_solution for x in group if x["g"].root == r)
            assert tried == np.flatnonzero(rm.ik_valid[r]).tolist()
        best = group[int(np.argmin(costs))]["g"]
        k = int(rm.subspace[best.root])
        assert k >= 0
        np.testing.assert_array_equal(rm.subspace == k, best.locked)
        np.testing.assert_array_equal(rm.q[best.locked], best.q[best.locked])
        assert rm.meta["subspace_costs"][k] == pytest.approx(min(costs))
        assert rm.meta["subspace_roots"][k] == [best.root, best.root_solution]
        kept_sets.append(best.locked)
        available &= ~best.locked
    # Disjoint, and together exactly the poses that belong to a subspace.
    total = np.sum(kept_sets, axis=0)
    assert total.max() == 1
    np.testing.assert_array_equal(total == 1, rm.subspace >= 0)


def test_growths_are_rooted_trees_with_consistent_costs(rm, growths):
    eps = rm.meta["params"]["epsilon"]
    assert growths
    for rec in growths:
        g, checker, available = rec["g"], rec["checker"], rec["available"]
        r, a = g.root, g.root_solution
        assert available[r] and g.locked[r] and rm.ik_valid[r, a]
        np.testing.assert_array_equal(g.q[r], rm.ik_q[r, a])
        assert g.solution[r] == a and g.parent[r] == -1 and g.path_cost[r] == 0
        assert not np.any(g.locked & ~available)
        assert np.isnan(g.q[~g.locked]).all() and np.all(g.solution[~g.locked] == -1)
        assert np.all(np.isinf(g.path_cost[~g.locked]))
        locked = np.flatnonzero(g.locked)
        assert fk_matches(g.q[locked], rm.poses[locked]).all()
        for j in locked[locked != r]:
            p = g.parent[j]
            assert p >= 0 and g.locked[p]
            assert j in checker.neighbours(p)
            step = np.abs(g.q[j] - g.q[p]).max()  # stored 2pi-consistently with the parent
            assert step < eps
            assert g.path_cost[j] == pytest.approx(g.path_cost[p] + step, abs=1e-9)
            np.testing.assert_allclose(kin.wrap_angle(g.q[j]), rm.ik_q[j, g.solution[j]], atol=1e-9)
        # c_max accounting: reached poses cost their path, unreached available ones c_max.
        want = g.path_cost[g.locked].sum() + rec["c_max"] * (available.sum() - g.locked.sum())
        assert g.cost == pytest.approx(want, rel=1e-12)
        assert rec["c_max"] == PARAMS.c_max


def test_build_is_deterministic(rm, space):
    again = build_roadmap(space, PARAMS)
    for k in ARRAYS:
        np.testing.assert_array_equal(getattr(again, k), getattr(rm, k), err_msg=k)
    strip = lambda m: {k: v for k, v in m.items() if k != "build_time_s"}  # noqa: E731
    assert strip(again.meta) == strip(rm.meta)


def test_bad_parameters_are_rejected(space):
    for bad in (dict(epsilon=0.0), dict(epsilon=float("nan")), dict(radius=-1.0),
                dict(threshold=float("inf")), dict(roots=0), dict(max_subspaces=0)):
        with pytest.raises(CBLError):
            HAPParams(**bad).resolved(space)
