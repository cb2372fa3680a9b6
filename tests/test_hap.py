"""HAP, the Hausdorff approximation planner: pose set, task-space graph, subspaces, the
roadmap file and cache, the constraint query, the comparison with free IK choice, the
coverage of demonstrations, and the `cbl hap` commands.

Everything is built on a coarse grid (8 cm, four tool rolls: +50, +40, -40, -50 degrees) so
the module builds in a few seconds. The two roll groups are too far apart in the pose
metric to be neighbours, so the decomposition finds several subspaces.
"""
import dataclasses
import json
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest

import hap.subspaces
from cbl_core import ur5_kinematics as kin
from cbl_core.errors import CBLError
from cbl_core.ur5_collision import UR5CollisionModel
from cbl_core.ur5_model import PUSHER_LENGTH, PUSHER_RADIUS
from hap.build import HAPParams, build_roadmap, default_cache_dir, fingerprint, load_or_build
from hap.graph import WRIST_RADIUS, joint_delta, task_space_graph
from hap.metric import ORIENTATION_WEIGHT, pose_embedding, pose_metric
from hap.pose_set import build_pose_set
from hap.roadmap import REQUIRED, Roadmap

TASK = "CBL-CubePushDifficult-v0"
OTHER_TASK = "CBL-CubePushSimple-v0"
ROLLS = (0, 1, 9, 10)  # indices into PUSH_ROLLS_DEG: +50, +40, -40, -50 degrees
PARAMS = HAPParams(roots=2, max_subspaces=3)
ARRAYS = ("poses", "q", "subspace", "edges", "ik_q", "ik_valid")
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def run_cli(*args, env=None, timeout=240):
    p = subprocess.run([sys.executable, "-m", "cbl", *args], capture_output=True, text=True,
                       timeout=timeout, env=env)
    return p.returncode, p.stdout, p.stderr


def assert_one_line_error(rc, err):
    assert rc != 0
    lines = [l for l in err.strip().splitlines() if l.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err and "error" in lines[0]


def coarse_space(resolution=0.08, rolls=ROLLS):
    from actors.hap_spaces import task_space
    s = task_space(TASK)
    return dataclasses.replace(s, resolution=resolution,
                               orientations=[s.orientations[i] for i in rolls])


@pytest.fixture(scope="module")
def space():
    return coarse_space()


@pytest.fixture(scope="module")
def model():
    return UR5CollisionModel()


@pytest.fixture(scope="module")
def built(space):
    """The coarse roadmap, with every growth the decomposition tried (spied on grow)."""
    growths = []
    real_grow = hap.subspaces.grow

    def spy(checker, available, root, root_solution, c_max):
        g = real_grow(checker, available, root, root_solution, c_max)
        growths.append({"checker": checker, "available": available.copy(), "c_max": c_max, "g": g})
        return g

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(hap.subspaces, "grow", spy)
        rm = build_roadmap(space, PARAMS)
    return rm, growths


@pytest.fixture(scope="module")
def rm(built):
    return built[0]


@pytest.fixture(scope="module")
def growths(built):
    return built[1]


@pytest.fixture(scope="module")
def pose_set(space, model):
    return build_pose_set(space, model)


@pytest.fixture(scope="module")
def graph(rm, pose_set, space):
    return task_space_graph(pose_set, rm.meta["params"]["radius"], space.obstacles)


@pytest.fixture(scope="module")
def rm_file(rm, tmp_path_factory):
    path = tmp_path_factory.mktemp("roadmap") / "push.npz"
    rm.save(path)
    return path


@pytest.fixture(scope="module")
def demos_dir(tmp_path_factory):
    from actors.demo_recording import record_demos
    out = tmp_path_factory.mktemp("demos") / TASK
    record_demos(TASK, num=2, seed=0, out_dir=out, progress=False)
    return out


def _fk_matches(q, poses):
    dp, dr = kin.pose_distance(kin.fk(q), poses)
    return (dp <= 1e-6) & (dr <= 1e-6)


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
    assert _fk_matches(q, poses).all()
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
    assert _fk_matches(q, rm.poses[locked]).all()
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
        assert _fk_matches(g.q[locked], rm.poses[locked]).all()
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


# ----------------------------------------------------------------------------- storage
def test_save_load_round_trip(rm, rm_file):
    with np.load(rm_file, allow_pickle=False) as z:
        assert set(REQUIRED) <= set(z.files)
        assert {"poses", "q", "subspace", "edges", "meta"} <= set(z.files)
    back = Roadmap.load(rm_file, task=TASK)
    for k in ARRAYS:
        np.testing.assert_array_equal(getattr(back, k), getattr(rm, k), err_msg=k)
    for k, v in rm.meta.items():
        assert back.meta[k] == v, k
    m = back.meta
    assert m["task"] == TASK
    for k in ("epsilon", "radius", "threshold"):
        assert isinstance(m["params"][k], float)
    assert m["space"]["resolution"] == 0.08
    assert isinstance(m["build_time_s"], float) and m["build_time_s"] > 0
    assert m["fingerprint"] == fingerprint(coarse_space(), PARAMS.resolved(coarse_space()))


def _arrays(path):
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _expect_load_error(path, *words, task=None):
    with pytest.raises(CBLError) as e:
        Roadmap.load(path, task=task)
    msg = str(e.value)
    assert "\n" not in msg
    for w in words:
        assert w in msg, msg
    return msg


def test_load_rejects_bad_files(rm_file, tmp_path):
    base = _arrays(rm_file)
    _expect_load_error(tmp_path / "missing.npz", "not found")
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(np.random.default_rng(0).bytes(3000))
    _expect_load_error(corrupt, "corrupt.npz", "not a readable")
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, weights=np.zeros(3), bias=np.ones(2))
    _expect_load_error(foreign, "not a CBL HAP roadmap")
    for k in REQUIRED:
        f = tmp_path / f"no_{k}.npz"
        np.savez(f, **{n: v for n, v in base.items() if n != k})
        _expect_load_error(f, repr(k))
    nan_q = dict(base, q=base["q"].copy())
    nan_q["q"][3, 2] = np.nan
    np.savez(tmp_path / "nan.npz", **nan_q)
    _expect_load_error(tmp_path / "nan.npz", "NaN")
    for bad in (len(base["poses"]), -1):
        edges = base["edges"].copy()
        edges[0, 1] = bad
        np.savez(tmp_path / "edges.npz", **dict(base, edges=edges))
        _expect_load_error(tmp_path / "edges.npz", "edges")
    np.savez(tmp_path / "shapes.npz", **dict(base, q=base["q"][:-1]))
    _expect_load_error(tmp_path / "shapes.npz", "shapes")
    np.savez(tmp_path / "meta.npz", **dict(base, meta=np.array("{not json")))
    _expect_load_error(tmp_path / "meta.npz", "JSON")
    meta = json.loads(str(base["meta"]))
    np.savez(tmp_path / "format.npz", **dict(base, meta=np.array(json.dumps(dict(meta, format="other")))))
    _expect_load_error(tmp_path / "format.npz", "not a CBL HAP roadmap")
    np.savez(tmp_path / "version.npz", **dict(base, meta=np.array(json.dumps(dict(meta, format_version=99)))))
    _expect_load_error(tmp_path / "version.npz", "version")
    with pytest.raises(CBLError):
        Roadmap.load(rm_file).save(tmp_path / "x.txt")


@pytest.mark.filterwarnings("ignore:invalid value encountered in cast:RuntimeWarning")
def test_load_rejects_nan_edges(rm_file, tmp_path):
    base = _arrays(rm_file)
    edges = base["edges"].astype(float)
    edges[0, 0] = np.nan
    np.savez(tmp_path / "nan_edges.npz", **dict(base, edges=edges))
    _expect_load_error(tmp_path / "nan_edges.npz", "edges")


def test_load_rejects_bad_subspace_labels(rm_file, tmp_path):
    base = _arrays(rm_file)
    np.savez(tmp_path / "labels.npz", **dict(base, subspace=np.full_like(base["subspace"], 7)))
    _expect_load_error(tmp_path / "labels.npz", "subspace")


def test_load_for_the_wrong_task_names_both(rm_file):
    _expect_load_error(rm_file, TASK, "CBL-DrawerPull-v0", task="CBL-DrawerPull-v0")


# ----------------------------------------------------------------------------- cache
def test_cache_reuses_rebuilds_and_survives_corruption(tmp_path, monkeypatch):
    tiny = coarse_space(resolution=0.12, rolls=(5, 6))
    params = HAPParams(roots=1, max_subspaces=1)
    first, cached = load_or_build(tiny, params, cache_dir=tmp_path)
    assert not cached
    files = list(tmp_path.glob("*.npz"))
    assert len(files) == 1 and first.meta["fingerprint"] in files[0].name
    t0 = time.perf_counter()
    second, cached = load_or_build(tiny, params, cache_dir=tmp_path)
    assert cached and time.perf_counter() - t0 < 1.0
    for k in ARRAYS:
        np.testing.assert_array_equal(getattr(second, k), getattr(first, k), err_msg=k)
    # A changed parameter is a different roadmap.
    other, cached = load_or_build(tiny, dataclasses.replace(params, epsilon=0.5), cache_dir=tmp_path)
    assert not cached and other.meta["fingerprint"] != first.meta["fingerprint"]
    assert other.meta["params"]["epsilon"] == 0.5
    assert len(list(tmp_path.glob("*.npz"))) == 2
    # A corrupt entry is rebuilt, and the rebuilt file is valid again.
    files[0].write_bytes(b"garbage" * 100)
    again, cached = load_or_build(tiny, params, cache_dir=tmp_path)
    assert not cached
    np.testing.assert_array_equal(again.q, first.q)
    assert Roadmap.load(files[0], task=TASK).meta["fingerprint"] == first.meta["fingerprint"]
    _, cached = load_or_build(tiny, params, cache_dir=tmp_path)
    assert cached
    _, cached = load_or_build(tiny, params, cache_dir=tmp_path, force=True)
    assert not cached
    monkeypatch.setenv("CBL_CACHE", str(tmp_path / "env_cache"))
    assert default_cache_dir() == tmp_path / "env_cache" / "hap"


# ----------------------------------------------------------------------------- constraint
def test_baseline_constraint_allows_every_pose(rm):
    c = rm.constraint("baseline")
    assert c.threshold == rm.meta["params"]["threshold"] == 0.08
    d, idx = c.distance(rm.poses)
    assert np.all(d <= 1e-12)
    np.testing.assert_array_equal(idx, np.arange(len(rm.poses)))
    assert c.passes(rm.poses).all() and c(rm.poses) is True


def test_hap_constraint_allows_exactly_the_roadmap(rm):
    c = rm.constraint("hap")
    np.testing.assert_array_equal(c.allowed, rm.poses[rm.roadmap_mask])
    d, _ = c.distance(rm.poses)
    assert np.all(d[rm.roadmap_mask] <= 1e-12)
    assert np.all(d[~rm.roadmap_mask] > 1e-6)  # the roadmap holds no pose twice
    strict = rm.constraint("hap", threshold=1e-9)
    np.testing.assert_array_equal(strict.passes(rm.poses), rm.roadmap_mask)
    with pytest.raises(CBLError):
        rm.constraint("nope")


def test_hap_constraint_threshold_semantics(rm):
    c = rm.constraint("hap")
    allowed = c.allowed
    t = c.threshold
    found = 0
    for i in range(len(allowed)):
        for axis in range(3):
            for sign in (1, -1):
                step = np.zeros(6)
                step[axis] = sign * t
                inside, outside = allowed[i] + 0.9 * step, allowed[i] + 1.1 * step
                d_in = pose_metric(np.repeat(inside[None], len(allowed), 0), allowed)
                d_out = pose_metric(np.repeat(outside[None], len(allowed), 0), allowed)
                # Only offsets whose nearest roadmap pose is the one they came from.
                if np.argmin(d_in) != i or np.partition(d_in, 1)[1] < 0.9 * t + 1e-3 or d_out.min() <= t + 1e-3:
                    continue
                d, idx = c.distance(inside[None])
                assert d[0] == pytest.approx(0.9 * t, abs=1e-9) and idx[0] == i
                assert c.passes(inside[None])[0] and c(inside[None]) is True
                d, _ = c.distance(outside[None])
                assert d[0] == pytest.approx(d_out.min(), abs=1e-9) and d[0] > t
                assert not c.passes(outside[None])[0] and c(outside[None]) is False
                assert c(np.stack([inside, outside])) is False
                found += 1
        if found >= 10:
            break
    assert found >= 10
    # The orientation term: a pure rotation by theta about the tool axis counts
    # ORIENTATION_WEIGHT * 2 sin(theta / 2).
    p = allowed[0]
    R = kin.axis_angle_to_matrix(p[3:]) @ kin.axis_angle_to_matrix(np.array([0, 0, 0.05]))
    rotated = np.concatenate([p[:3], kin.matrix_to_axis_angle(R)])
    assert pose_metric(p[None], rotated[None])[0] == pytest.approx(ORIENTATION_WEIGHT * 2 * np.sin(0.025), rel=1e-9)


def test_constraint_with_nan_poses_fails_without_raising(rm):
    c = rm.constraint("hap")
    batch = rm.poses[rm.roadmap_mask][:4].copy()
    batch[1, 0] = np.nan
    batch[2, 4] = np.inf
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ok = c.passes(batch)
        d, idx = c.distance(batch)
        verdict = c(batch)
    np.testing.assert_array_equal(ok, [True, False, False, True])
    assert np.isinf(d[1]) and idx[1] == -1 and np.isinf(d[2])
    assert verdict is False
    assert c(batch[[0, 3]]) is True
    assert isinstance(c(np.full((3, 6), np.nan)), bool) and c(np.full((3, 6), np.nan)) is False


# ----------------------------------------------------------------------------- comparison
def test_hap_is_smoother_than_free_ik(rm):
    from hap.compare import smoothness_comparison
    res = smoothness_comparison(rm, pairs=100, seed=0)
    assert res["pairs"] == 100
    for k in ("length_rad", "max_jump_rad"):
        assert res["hap"][k]["mean"] < res["free_ik"][k]["mean"], (k, res)
    assert res["hap"]["max_jump_rad"]["max"] <= rm.meta["params"]["epsilon"] * 3


# ----------------------------------------------------------------------------- coverage
def test_demo_coverage(rm, demos_dir, tmp_path):
    from actors.demo_recording import load_demos, record_demos
    from actors.hap_coverage import demo_coverage
    assert rm.meta["params"]["threshold"] == rm.meta["space"]["resolution"]
    res = demo_coverage(rm, demos_dir)
    _, demos = load_demos(demos_dir)
    assert res["task"] == TASK and res["demos"] == 2
    assert res["poses"] == sum(len(d.tool0_poses) for d in demos)
    for kind in ("hap", "baseline"):
        f = res[kind]["fraction_within"]
        assert isinstance(f, float) and 0.0 <= f <= 1.0
        assert res[kind]["threshold"] == 0.08
        assert res[kind]["max_distance"] >= res[kind]["p99_distance"] >= 0
    # The roadmap is a subset of the baseline poses.
    assert res["baseline"]["fraction_within"] >= res["hap"]["fraction_within"]
    other = tmp_path / "other"
    record_demos(OTHER_TASK, num=1, seed=0, out_dir=other, progress=False)
    with pytest.raises(CBLError) as e:
        demo_coverage(rm, other)
    assert OTHER_TASK in str(e.value) and TASK in str(e.value)


# ----------------------------------------------------------------------------- CLI
def test_cli_info_json(rm, rm_file):
    rc, out, err = run_cli("hap", "info", str(rm_file), "--json")
    assert rc == 0, err
    info = json.loads(out)
    for k in ("poses", "subspaces", "coverage", "epsilon", "build_time_s"):
        assert k in info, k
    assert info["poses"] == len(rm.poses) and info["epsilon"] == rm.meta["params"]["epsilon"]
    assert info["subspaces"] == int(rm.subspace.max()) + 1
    assert info["coverage"]["0"]["poses"] == int(rm.roadmap_mask.sum())


def test_cli_info_human(rm_file, capsys):
    from cbl.cli import main
    assert main(["hap", "info", str(rm_file)]) == 0
    out = capsys.readouterr().out
    assert TASK in out and "<- roadmap" in out


def test_cli_info_corrupt_file_is_one_line(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"\x00not a zip file" * 50)
    rc, out, err = run_cli("hap", "info", str(bad))
    assert_one_line_error(rc, err)
    assert "bad.npz" in err


def test_cli_plot_writes_png(rm_file, tmp_path, capsys):
    from cbl.cli import main
    out = tmp_path / "x.png"
    assert main(["hap", "plot", str(rm_file), "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == PNG_SIGNATURE and out.stat().st_size > 10_000
    assert main(["hap", "plot", str(rm_file), "--out", str(tmp_path / "x.jpg")]) == 2
    assert "--out" in capsys.readouterr().err
    assert not (tmp_path / "x.jpg").exists()


def test_cli_coverage_json(rm_file, demos_dir, capsys):
    from cbl.cli import main
    assert main(["hap", "coverage", "--roadmap", str(rm_file), "--demos", str(demos_dir), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert 0.0 <= res["hap"]["fraction_within"] <= 1.0 and res["task"] == TASK


def test_cli_build_coarse(tmp_path, monkeypatch, capsys):
    from cbl.cli import main
    monkeypatch.setenv("CBL_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "x.npz"
    args = ["hap", "build", "--task", TASK, "--resolution", "0.1", "--roots", "1",
            "--max-subspaces", "1", "--out", str(out), "--json"]
    assert main(args) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["from_cache"] is False and info["out"] == str(out)
    assert info["resolution"] == 0.1 and info["subspaces"] == 1
    rm = Roadmap.load(out, task=TASK)
    assert rm.meta["params"]["roots"] == 1 and rm.meta["params"]["max_subspaces"] == 1
    assert len(rm.poses) == info["poses"]
    assert len(list((tmp_path / "cache" / "hap").glob("*.npz"))) == 1  # the cache honours $CBL_CACHE
    assert main(args) == 0
    assert json.loads(capsys.readouterr().out)["from_cache"] is True


def test_cli_build_rejects_bad_arguments(tmp_path, monkeypatch, capsys):
    from cbl.cli import main
    monkeypatch.setenv("CBL_CACHE", str(tmp_path))  # never ~/.cache, even if it got that far
    base = ["hap", "build", "--task", TASK, "--roots", "1", "--max-subspaces", "1"]
    assert main(base + ["--out", str(tmp_path / "x.txt")]) == 2
    assert main(base + ["--resolution", "0.001", "--out", str(tmp_path / "x.npz")]) == 2
    assert main(base + ["--epsilon", "-1", "--resolution", "0.1", "--out", str(tmp_path / "x.npz")]) == 2
    err = capsys.readouterr().err
    assert err.count("cbl: error:") == 3 and "Traceback" not in err
    assert not list(tmp_path.iterdir())
