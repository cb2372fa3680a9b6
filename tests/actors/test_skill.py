"""Skill model (GMM/GMR, theta), delta-theta refinement, the SAC-GMM episode, SAC itself,
checkpoints, and the train/eval command line."""
import json

import numpy as np
import pytest
import torch

import actors  # noqa: F401
from actors.demo_recording import record_demos
from actors.skill_episode import EpisodeConfig, SkillRefinementEnv, default_config, observation_dim
from actors.skills import fit_from_demos
from cbl_core import ur5_kinematics as kin
from cbl_core.errors import CBLError
from cbl_core.refinement import DeltaThetaConfig, ThetaRefinement
from cbl_core.skill_model import SkillModel, fit_skill_model, gmr_reference

pytestmark = pytest.mark.slow  # simulator episodes, demonstrations or training: not in make test-fast

TASK = "CBL-CubePushSimple-v0"


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("skill_demos")
    record_demos(TASK, num=6, seed=0, out_dir=out, progress=False)
    return out


@pytest.fixture(scope="module")
def model(demos):
    return fit_from_demos(demos, k=5, seed=0)


# ----------------------------------------------------------------------------- skill model
def test_gmr_equals_reference(model):
    phase = np.linspace(0, 1, 200)
    np.testing.assert_allclose(model.regress(phase), gmr_reference(model, phase), atol=1e-10, rtol=0)
    theta = model.theta + np.random.default_rng(0).normal(0, 0.02, model.theta.shape)
    theta[:model.k] = np.abs(theta[:model.k])
    np.testing.assert_allclose(model.regress(phase, theta), gmr_reference(model, phase, theta), atol=1e-10)


def test_gmr_follows_the_demonstrations(demos, model):
    from actors.demo_recording import load_demos
    _, ds = load_demos(demos)
    T = model.duration
    grid = np.linspace(0, 1, T)
    mean = np.mean([np.stack([np.interp(grid, np.linspace(0, 1, len(d.tool0_poses)), d.tool0_poses[:, j])
                              for j in range(3)], 1) for d in ds], 0)
    err = np.linalg.norm(model.trajectory(T)[:, :3] - mean, axis=1)
    assert err.mean() <= 0.01


def test_fit_is_deterministic(demos):
    from actors.demo_recording import load_demos
    _, ds = load_demos(demos)
    a = fit_skill_model([d.tool0_poses for d in ds], k=4, seed=3)
    b = fit_skill_model([d.tool0_poses for d in ds], k=4, seed=3)
    np.testing.assert_array_equal(a.means, b.means)
    np.testing.assert_array_equal(a.priors, b.priors)


def test_bic_picks_k_in_range(demos):
    from actors.demo_recording import load_demos
    _, ds = load_demos(demos)
    m = fit_skill_model([d.tool0_poses for d in ds], k_range=(2, 4), seed=0, n_init=1)
    assert 2 <= m.k <= 4


def test_save_load_round_trip_and_bad_files(model, tmp_path):
    model.save(tmp_path / "m.json")
    m2 = SkillModel.load(tmp_path / "m.json")
    np.testing.assert_array_equal(m2.theta, model.theta)
    np.testing.assert_array_equal(m2.regress(np.linspace(0, 1, 50)), model.regress(np.linspace(0, 1, 50)))
    d = json.loads((tmp_path / "m.json").read_text())
    d["means"][0][2] = float("nan")
    (tmp_path / "nan.json").write_text(json.dumps(d))
    with pytest.raises(CBLError, match="NaN"):
        SkillModel.load(tmp_path / "nan.json")
    (tmp_path / "junk.json").write_text("{not json")
    with pytest.raises(CBLError):
        SkillModel.load(tmp_path / "junk.json")
    with pytest.raises(CBLError, match="not found"):
        SkillModel.load(tmp_path / "missing.json")


def test_theta_flatten_round_trip(model):
    pr, mu = model.split_theta(model.theta)
    np.testing.assert_array_equal(pr, model.priors)
    np.testing.assert_array_equal(mu, model.means[:, 1:])
    np.testing.assert_array_equal(model.join_theta(pr, mu), model.theta)
    assert model.theta_dim() == 7 * model.k


# ----------------------------------------------------------------------------- delta theta
@pytest.mark.parametrize("scale", ["fixed", "fixed-z", "spread"])
def test_delta_theta_scaling_bounds_and_reset(model, scale):
    cfg = DeltaThetaConfig(mean_scale=scale.removesuffix("-z"), position_step_z=0.004 if scale == "fixed-z" else None)
    ref = ThetaRefinement(model, cfg)
    base_pr, base_mu = model.split_theta(ref.base)
    if scale.startswith("fixed"):
        z_step = cfg.position_step if cfg.position_step_z is None else cfg.position_step_z
        step = np.array([cfg.position_step] * 2 + [z_step] + [cfg.rotation_step] * 3) * np.ones_like(base_mu)
        bound = np.array([cfg.position_bound] * 3 + [cfg.rotation_bound] * 3) * np.ones_like(base_mu)
    else:  # the demonstrations' spread per component and axis, floored
        floor = np.array([cfg.spread_floor_position] * 3 + [cfg.spread_floor_rotation] * 3)
        spread = np.maximum(model.pose_spread(), floor)
        step, bound = cfg.spread_step * spread, cfg.spread_bound * spread
        assert spread.shape == base_mu.shape and np.ptp(spread) > 0  # not one step for all
    a = np.zeros(ref.action_dim)
    a[model.k:] = 0.5
    th = ref.apply(a)
    _, mu = model.split_theta(th)
    np.testing.assert_allclose(mu - base_mu, 0.5 * step)
    np.testing.assert_allclose(ref.progress()[model.k:].reshape(base_mu.shape), 0.5 * step / bound)
    for _ in range(100):  # accumulate far past the bounds
        th = ref.apply(np.ones(ref.action_dim) * 5)  # also clipped to [-1, 1]
    pr, mu = model.split_theta(th)
    assert np.all(np.abs(mu - base_mu) <= bound + 1e-12)
    np.testing.assert_allclose(np.abs(mu - base_mu), bound)
    np.testing.assert_allclose(pr.sum(), 1.0)
    for _ in range(100):
        th = ref.apply(-np.ones(ref.action_dim))
    pr, _ = model.split_theta(th)
    assert np.all(pr >= cfg.prior_floor / (1 + model.k * cfg.prior_floor) - 1e-12)
    np.testing.assert_allclose(pr.sum(), 1.0)
    np.testing.assert_array_equal(ref.reset(), ref.base)
    with pytest.raises(CBLError):
        ref.apply(np.full(ref.action_dim, np.nan))
    with pytest.raises(CBLError):
        ref.apply(np.zeros(3))
    with pytest.raises(CBLError, match="mean_scale"):
        ThetaRefinement(model, DeltaThetaConfig(mean_scale="metres"))


def test_pose_spread_is_the_conditional_std_given_time(model):
    c = model.covariances
    for k in range(model.k):
        cond = c[k, 1:, 1:] - np.outer(c[k, 1:, 0], c[k, 0, 1:]) / c[k, 0, 0]
        np.testing.assert_allclose(model.pose_spread()[k], np.sqrt(np.diag(cond)))


def test_fit_means_recovers_the_means_and_follows_a_moved_trajectory(model):
    phase = np.linspace(0.0, 1.0, 90)
    y = model.regress(phase)
    np.testing.assert_allclose(model.fit_means(phase, y), model.means[:, 1:], atol=1e-9)
    moved = y + np.array([0.04, -0.03, 0.0, 0.0, 0.0, 0.1])
    mu = model.fit_means(phase, moved)
    np.testing.assert_allclose(model.regress(phase, model.join_theta(model.priors, mu)), moved, atol=1e-9)


# ----------------------------------------------------------------------------- episode
@pytest.fixture(scope="module")
def skill_env(model):
    env = SkillRefinementEnv(TASK, model, config=default_config(TASK))
    yield env
    env.close()


def test_episode_gym_api_and_theta_reset(skill_env):
    obs, info = skill_env.reset(seed=1)
    # every task's default s holds the episode's progress after x_o and x_g
    assert obs.shape == (6 + 1 + skill_env.model.theta_dim(),) and skill_env.observation_space.contains(obs)
    np.testing.assert_array_equal(info["theta"], skill_env.refinement.base)
    assert skill_env.action_space.shape == (skill_env.model.theta_dim(),)
    obs2, r, term, trunc, info = skill_env.step(skill_env.action_space.sample())
    assert np.isfinite(r) and obs2.shape == obs.shape
    assert info["steps"] == skill_env.config.batch_steps or term
    assert not np.allclose(skill_env.refinement.theta, skill_env.refinement.base)
    obs, info = skill_env.reset(seed=1)
    np.testing.assert_array_equal(skill_env.refinement.theta, skill_env.refinement.base)


def test_progress_observation_is_the_default_and_a_stored_config_without_it_has_none():
    assert EpisodeConfig().progress_obs
    stored = EpisodeConfig(batch_steps=40).to_dict()
    assert EpisodeConfig.from_dict(stored) == EpisodeConfig(batch_steps=40)
    del stored["progress_obs"]  # a checkpoint from before the field
    assert not EpisodeConfig.from_dict(stored).progress_obs


def test_progress_observation_shows_batch_and_accumulated_theta(model):
    env = SkillRefinementEnv(TASK, model, config=EpisodeConfig(progress_obs=True))
    try:
        k = env.refinement.action_dim
        obs, _ = env.reset(seed=1)
        assert obs.shape == (6 + 1 + k,) and np.all(obs[6:] == 0)
        assert observation_dim(env.config, k) == obs.shape[0] and observation_dim(EpisodeConfig(progress_obs=False), k) == 6
        a = np.zeros(k, np.float32)
        a[model.k:] = 0.5
        obs, *_ = env.step(a)
        assert obs[6] == pytest.approx(0.1 / env.config.batches)  # batch 1 of nu, times 0.1
        np.testing.assert_allclose(obs[7:], 0.1 * env.refinement.progress(), rtol=1e-6)
        assert np.all(obs[7 + model.k:] > 0)
    finally:
        env.close()


def test_episode_lasts_nu_batches_with_zero_action(skill_env):
    skill_env.reset(seed=2)
    n = 0
    done = False
    while not done:
        _, _, term, trunc, info = skill_env.step(np.zeros(skill_env.action_space.shape))
        n += 1
        done = term or trunc
    assert n == skill_env.config.batches or info["success"]
    # The skill's end is terminal (paper eq. 2 sums over the nu batches), never a truncation
    # that SAC would bootstrap past.
    assert term and not trunc


def test_the_skill_stays_on_its_ik_branch_and_a_rollout_counts_switches(skill_env):
    from actors.episode_rollout import run_episode

    ep = run_episode(skill_env, 2, lambda o: np.zeros(skill_env.action_space.shape))
    assert ep["branch_switches"] == 0 and not ep["arm_collision"]
    # Every joint target on the other wrist branch of the pose nearest-IK chose: each step switches.
    from actors import skill_episode

    real = skill_episode.track_poses

    def other_wrist(poses, q, references=None):
        targets, ok = real(poses, q)
        res = kin.ik(kin.fk(targets), q_ref=targets)
        here = kin.branch_of(targets)
        flip = np.where(np.arange(len(targets)) % 2 == 0, here ^ 1, here)
        return res.q[np.arange(len(targets)), flip], ok & res.valid[np.arange(len(targets)), flip]

    skill_episode.track_poses = other_wrist
    try:
        skill_env.reset(seed=2)
        _, _, _, _, info = skill_env.step(np.zeros(skill_env.action_space.shape))
    finally:
        skill_episode.track_poses = real
    assert info["steps"] >= 2 and info["branch_switches"] >= info["steps"] - 1


def test_roadmap_execution_tracks_the_roadmap_branch_and_nearest_ik_the_arm(skill_env):
    """Execution "roadmap" takes each pose's IK solution nearest the roadmap's configuration
    there; nearest-IK tracking the one nearest the arm's."""
    from dataclasses import replace

    from actors.pose_controller import track_poses
    from hap.roadmap import PoseConstraint

    skill_env.reset(seed=2)
    poses = skill_env.batch_poses(0)
    q0 = skill_env.qpos()
    near, ok = track_poses(poses, q0)
    res = kin.ik(poses, q_ref=near)
    flipped = res.q[np.arange(len(poses)), kin.branch_of(near) ^ 1]  # the other wrist
    assert ok.all() and res.valid[np.arange(len(poses)), kin.branch_of(near) ^ 1].all()
    on_roadmap, _ = track_poses(poses, q0, references=flipped)
    assert (kin.branch_of(on_roadmap) == kin.branch_of(flipped)).all()
    assert (kin.branch_of(near) != kin.branch_of(flipped)).all()
    # the env follows the attached roadmap only with execution "roadmap"
    skill_env.branch_reference = PoseConstraint(poses, 0.04, "probe", configurations=flipped, branch_tolerance=1.0)
    try:
        assert skill_env.branch_references(poses) is None
        config = skill_env.config
        skill_env.config = replace(config, execution="roadmap")
        np.testing.assert_allclose(skill_env.branch_references(poses), flipped)
        targets, _, _ = skill_env.track(poses)
        assert (kin.branch_of(targets) == kin.branch_of(flipped)).all()
    finally:
        skill_env.branch_reference, skill_env.config = None, config


def test_episode_ends_on_collision(skill_env):
    """Drive every position mean down into the table: the episode ends with a collision."""
    skill_env.reset(seed=3)
    a = np.zeros(skill_env.action_space.shape)
    k = skill_env.model.k
    a[k:] = np.tile([0, 0, -1, 0, 0, 0], k)
    for _ in range(skill_env.config.batches):
        _, r, term, trunc, info = skill_env.step(a)
        if term or trunc:
            break
    assert term and info["collision"] and not info["violation"]
    assert r < 0


def test_episode_ends_on_constraint_violation(model):
    calls = []

    def refuse_all(poses):
        calls.append(np.asarray(poses).shape)
        return False

    env = SkillRefinementEnv(TASK, model, constraint=refuse_all, config=default_config(TASK))
    env.reset(seed=4)
    q0 = env.qpos()
    _, r, term, trunc, info = env.step(np.zeros(env.action_space.shape))
    assert term and info["violation"] and not info["collision"] and info["steps"] == 0
    assert calls == [(env.config.batch_steps, 6)]
    np.testing.assert_allclose(env.qpos(), q0)  # nothing was executed
    assert r == -env.config.violation_penalty
    env.close()


def test_batch_runs_up_to_the_first_refused_pose(model):
    class RefuseFrom:
        """Passes the first `k` poses of each batch, refuses the rest."""

        def __init__(self, k):
            self.k = k

        def passes(self, poses, reached=None, q=None):
            return np.arange(len(poses)) < self.k

        def __call__(self, poses):
            return bool(self.passes(poses).all())

    env = SkillRefinementEnv(TASK, model, constraint=RefuseFrom(7), config=default_config(TASK))
    try:
        env.reset(seed=4)
        q0 = env.qpos()
        _, r, term, trunc, info = env.step(np.zeros(env.action_space.shape))
        assert term and info["violation"] and not info["collision"] and info["steps"] == 7
        assert not np.allclose(env.qpos(), q0)  # the seven allowed poses ran
        assert r < -env.config.violation_penalty + 1.0  # the penalty, plus at most the dense reward
        env.constraint = RefuseFrom(10**6)
        env.reset(seed=4)
        _, _, term, _, info = env.step(np.zeros(env.action_space.shape))
        assert not info["violation"] and info["steps"] == env.config.batch_steps
    finally:
        env.close()


def test_observation_noise_is_seeded(model):
    cfg = default_config(TASK, training=True)
    env = SkillRefinementEnv(TASK, model, config=cfg)
    a, _ = env.reset(seed=5)
    b, _ = env.reset(seed=5)
    c, _ = env.reset(seed=6)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    env.close()


def test_bad_episode_config():
    with pytest.raises(ValueError):
        EpisodeConfig(reward="whatever")
    with pytest.raises(ValueError):
        EpisodeConfig(batch_steps=0)
    with pytest.raises(ValueError, match="execution"):
        EpisodeConfig(execution="teleport")


# ----------------------------------------------------------------------------- SAC
def test_wrapper_over_gym_make(model):
    """The documented way to drive it from any SAC: wrap gym.make's env."""
    import gymnasium as gym
    base = gym.make(TASK, sim_backend="physx_cpu")
    env = SkillRefinementEnv(TASK, model, env=base)
    obs, _ = env.reset(seed=0)
    obs, r, term, trunc, info = env.step(np.zeros(env.action_space.shape, np.float32))
    assert obs.shape == env.observation_space.shape and np.isfinite(r) and info["steps"] == env.config.batch_steps
    env.close()


def test_plain_sac_episode_ends_terminal_at_its_horizon():
    """Plain SAC's horizon is terminal too (no bootstrapping past it), and s shows the time left."""
    from actors.ee_delta_env import OBS_DIM, EEDeltaEnv

    env = EEDeltaEnv(TASK, EpisodeConfig(batch_steps=4, batches=2))
    try:
        obs, _ = env.reset(seed=4)
        assert obs.shape == (OBS_DIM,) and obs[-1] == pytest.approx(0.1)
        lefts, done, n = [obs[-1]], False, 0
        while not done:
            obs, _, term, trunc, info = env.step(np.zeros(6, np.float32))
            lefts.append(obs[-1])
            n += 1
            done = term or trunc
        assert term and not trunc
        assert n == 8 or info["success"] or info["collision"]
        assert np.all(np.diff(lefts) < 0) and lefts[-1] == pytest.approx(0.1 * (1 - n / 8))
    finally:
        env.close()


def test_the_demonstration_cache_is_keyed_by_the_sources_that_shape_it(monkeypatch, tmp_path):
    """A task's cached demonstrations and skill model are found again only while its
    module, the robot and the demonstrator are unchanged (a stale cache once kept the
    shelf's demonstrations from before its beam)."""
    from pathlib import Path

    import actors.skills as skills

    monkeypatch.setenv("CBL_CACHE", str(tmp_path))
    shelf, simple = skills.demos_dir("CBL-CubePushShelf-v0"), skills.demos_dir(TASK)
    assert shelf.parent == simple.parent == tmp_path / "demos" and shelf.name != simple.name
    assert skills.demos_dir(TASK) == simple  # stable while nothing changes
    real = Path.read_bytes
    skills._source_key.cache_clear()
    monkeypatch.setattr(Path, "read_bytes", lambda p: real(p) + (b"#" if p.name == "demonstrator.py" else b""))
    try:
        assert skills.demos_dir(TASK) != simple
    finally:
        monkeypatch.undo()
        skills._source_key.cache_clear()
    with pytest.raises(CBLError):
        skills.demos_dir("CBL-NoSuchTask-v0")
