"""HAP roadmap files, cache, constraint query, comparison, coverage and CLI."""
import dataclasses
import json
import time
import warnings

import numpy as np
import pytest

from cbl_core import ur5_kinematics as kin
from cbl_core.errors import CBLError
from hap.build import HAPParams, default_cache_dir, fingerprint, load_or_build
from hap.metric import ORIENTATION_WEIGHT, pose_metric
from hap.roadmap import REQUIRED, Roadmap
from hap_helpers import ARRAYS, OTHER_TASK, PARAMS, PNG_SIGNATURE, TASK, coarse_space
from helpers import assert_one_line_error, run_cli, run_main

pytestmark = pytest.mark.slow  # simulator episodes, demonstrations or training: not in make test-fast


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


def test_the_branch_constraint_holds_the_arm_to_the_roadmaps_configurations(rm):
    from cbl_core import ur5_kinematics as kin

    c = rm.constraint("hap", mode="paper", branch=True)
    mask = rm.roadmap_mask
    assert c.follows_branch and c.name.endswith(":branch") and c.mode == "paper"
    assert c.branch_tolerance == rm.meta["params"]["epsilon"]
    poses, q = rm.poses[mask], rm.q[mask]
    assert c.passes(poses, q=q).all()  # the roadmap's own configurations
    # the same poses with each one's IK solution farthest from the roadmap's: another branch
    sols = rm.ik_q[mask]
    far = np.abs(kin.wrap_angle(sols - q[:, None])).max(-1)
    far[~rm.ik_valid[mask]] = -1
    other = sols[np.arange(len(q)), far.argmax(1)]
    assert far.max(1).min() > c.branch_tolerance
    assert not c.passes(poses, q=other).any()
    assert c.passes(poses).all()  # no joint targets: membership alone
    assert not rm.constraint("hap").follows_branch
    with pytest.raises(CBLError, match="branch"):
        rm.constraint("baseline", branch=True)


def test_the_shelf_alone_holds_hap_to_its_branch():
    from actors.skill_episode import TASK_DEFAULTS, default_config

    held = [t for t in TASK_DEFAULTS if default_config(t).hap_branch]
    assert held == ["CBL-CubePushShelf-v0"]
    assert default_config("CBL-CubePushShelf-v0", settings="paper").hap_branch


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


def test_paper_mode_admits_a_pose_only_where_its_nearest_grid_pose_is_allowed(rm):
    """The paper's constraint (issue 29): no tool check; a pose counts as reached only when
    the grid pose nearest it is allowed, however near an allowed neighbour it lies."""
    grid = rm.grid_poses()
    assert len(grid) == rm.meta["grid_poses"] and len(rm.excluded_grid_poses(rm.roadmap_mask)) > 0
    for kind, mask in (("baseline", np.ones(len(rm.poses), bool)), ("hap", rm.roadmap_mask)):
        paper, ours = rm.constraint(kind, mode="paper"), rm.constraint(kind, tool_margin=None)
        assert paper.mode == "paper" and paper.tool_margin is None and ours.mode == "clearance"
        assert paper.member(rm.poses[mask]).all()
        out = paper.excluded
        assert len(out) == len(grid) - mask.sum()
        assert not paper.member(out).any()  # an excluded grid pose is out, at any threshold
        # Poses scattered about the grid, against the definition by brute force: in exactly
        # when the grid pose nearest them is allowed and within the threshold.
        rng = np.random.default_rng(0)
        res = rm.meta["space"]["resolution"]
        probe = grid[rng.integers(0, len(grid), 400)] + np.concatenate(
            [rng.uniform(-res, res, (400, 3)), rng.normal(0, 0.05, (400, 3))], 1)
        d = np.stack([pose_metric(np.repeat(p[None], len(grid), 0), grid) for p in probe])
        allowed_grid = np.isin(np.arange(len(grid)), np.flatnonzero(
            np.min(np.stack([pose_metric(np.repeat(g[None], mask.sum(), 0), rm.poses[mask]) for g in grid]), 1) < 1e-9))
        nearest = d.argmin(1)
        expected = allowed_grid[nearest] & (d.min(1) <= paper.threshold)
        np.testing.assert_array_equal(paper.member(probe), expected)
        assert 0 < expected.sum() < len(probe)
        # The clearance mode admits some of those the paper's refuses: within the threshold
        # of an allowed pose, though an excluded grid pose is nearer.
        assert (ours.member(probe) & ~expected).any()
    # A pose nudged off an allowed grid pose stays in as long as that pose is the nearest.
    hap = rm.constraint("hap", mode="paper")
    nudged = hap.allowed + np.array([0.2 * rm.meta["space"]["resolution"], 0, 0, 0, 0, 0])
    assert hap.member(nudged).mean() > 0.5
    assert not hap.tool_clear(np.full((1, 6), np.nan)).any()  # NaN is never clear, tool check or not
    with pytest.raises(CBLError):
        rm.constraint("hap", mode="nope")


def test_info_says_whether_haps_mechanism_acts(rm):
    info = rm.info()
    assert info["roadmap_fraction"] == pytest.approx(rm.roadmap_mask.mean())
    counts = np.bincount(rm.subspace[rm.subspace >= 0])
    assert info["subspaces_over_5_percent"] == int(np.sum(counts > 0.05 * len(rm.poses)))


def test_hap_constraint_threshold_semantics(rm):
    c = rm.constraint("hap", tool_margin=None)  # membership alone (the tool check is below)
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
    from cbl.experiments.demo_coverage import demo_coverage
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
    rc, out, err = run_main("hap", "info", str(bad))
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
