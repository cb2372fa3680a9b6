"""The CBL tasks: resets, seeding, observations and noise, hand-placed states, collision
and success evaluation, and the scripted demonstrator."""
import math

import numpy as np
import pytest
import torch

import actors
import actors.demonstrator as demo
from actors.tasks import cube_push_simple as push
from actors.tasks import drawer_pull as drawer
from actors.ur5_agent import REST_QPOS
from cbl_core import ur5_kinematics as kin
from cbl_core.ur5_model import TCP_OFFSET

pytestmark = pytest.mark.slow  # simulator episodes, demonstrations or training: not in make test-fast

SIMPLE, DIFFICULT, DRAWER = "CBL-CubePushSimple-v0", "CBL-CubePushDifficult-v0", "CBL-DrawerPull-v0"
SHELF = "CBL-CubePushShelf-v0"
ALL_TASKS = [DRAWER, SIMPLE, DIFFICULT, SHELF]
R_DOWN = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # tool pointing down


def test_task_ids_registered():
    assert set(actors.TASK_IDS) == set(ALL_TASKS)


# ----------------------------------------------------------------------------- helpers
def qpos(env):
    return env.unwrapped.agent.robot.get_qpos()[0].cpu().numpy().astype(np.float64)


def hold(env, n, q=None):
    """Step n times commanding q (default: the current qpos); returns (obs, info) lists."""
    q = qpos(env) if q is None else np.asarray(q, float)
    out = []
    for _ in range(n):
        obs, _, _, _, info = env.step(q.astype(np.float32))
        out.append((obs, info))
    return out


def tcp_down_qpos(tcp, q_ref):
    """Joint configuration (nearest to q_ref) putting the TCP at `tcp`, tool pointing down."""
    pose = np.concatenate([np.asarray(tcp, float) - R_DOWN @ TCP_OFFSET, kin.matrix_to_axis_angle(R_DOWN)])
    q, ok = kin.nearest_ik(pose, q_ref)
    assert bool(ok), tcp
    return q


def initial_condition(env, obs):
    """The sampled IC as a flat tensor: robot qpos and the task's object placement."""
    ex = obs["extra"]
    if "cube_pose" in ex:
        parts = [ex["cube_pose"], ex["goal_pos"]]
    else:
        parts = [ex["cabinet_pose"], ex["drawer_qpos"]]
    return torch.cat([obs["agent"]["qpos"].reshape(1, -1)] + [p.reshape(1, -1) for p in parts], -1)


def to_bool(x):
    return bool(torch.as_tensor(x).reshape(-1)[0])


@pytest.fixture(scope="module")
def envs(make_cbl_env):
    return {t: make_cbl_env(t, "pd_joint_pos") for t in ALL_TASKS}


@pytest.fixture(scope="module")
def noisy_env(make_cbl_env):
    return make_cbl_env(SIMPLE, "pd_joint_pos", obs_noise_std=0.01)


# ----------------------------------------------------------------------------- resets, seeding
@pytest.mark.parametrize("task", ALL_TASKS)
def test_reset_and_hold_still(envs, task):
    env = envs[task]
    ics = []
    for seed in (0, 1, 2):
        obs, info = env.reset(seed=seed)
        ics.append(initial_condition(env, obs))
        assert not to_bool(info["collision"]) and not to_bool(info["success"])
        steps = hold(env, 20)
        for o, inf in [(obs, info)] + steps:
            for key in ("x_o", "x_g"):
                v = o["extra"][key]
                assert tuple(v.shape) == (1, 3), key
                assert torch.isfinite(v).all(), key
                assert tuple(inf[key].shape) == (1, 3)
            assert not to_bool(inf["collision"]), "holding still at the start collided"
            assert not to_bool(inf["success"])
        # Same seed, same initial condition (also after other episodes ran).
        obs2, _ = env.reset(seed=seed)
        assert torch.equal(initial_condition(env, obs2), ics[-1])
    for i in range(len(ics)):
        for j in range(i + 1, len(ics)):
            assert not torch.allclose(ics[i], ics[j]), "different seeds gave the same IC"


@pytest.mark.parametrize("task", [SIMPLE, DIFFICULT])
def test_cube_ic_ranges(envs, task):
    env = envs[task]
    u = env.unwrapped
    for seed in range(5):
        obs, _ = env.reset(seed=seed)
        cube = obs["extra"]["cube_pose"][0, :3].numpy().astype(float)
        goal = obs["extra"]["goal_pos"][0].numpy().astype(float)
        gap = cube[1] - push.CUBE_HALF - push.WALL_FACE_Y
        assert u.cube_x_range[0] - 1e-6 <= cube[0] <= u.cube_x_range[1] + 1e-6
        assert u.gap_range[0] - 1e-6 <= gap <= u.gap_range[1] + 1e-6
        assert cube[2] == pytest.approx(push.CUBE_HALF, abs=1e-4)
        np.testing.assert_allclose(goal[:2], cube[:2] + [push.PUSH_DISTANCE, 0.0], atol=1e-5)
        assert np.max(np.abs(qpos(env) - REST_QPOS)) <= u.robot_start_noise + 1e-6


def test_drawer_ic_ranges(envs):
    env = envs[DRAWER]
    u = env.unwrapped
    for seed in range(5):
        obs, _ = env.reset(seed=seed)
        x, y, z, yaw = obs["extra"]["cabinet_pose"][0].numpy().astype(float)
        assert u.cabinet_x_range[0] - 1e-6 <= x <= u.cabinet_x_range[1] + 1e-6
        assert u.cabinet_y_range[0] - 1e-6 <= y <= u.cabinet_y_range[1] + 1e-6
        assert u.cabinet_yaw_range[0] - 1e-5 <= yaw <= u.cabinet_yaw_range[1] + 1e-5
        assert z == pytest.approx(0.0, abs=1e-6)
        assert float(obs["extra"]["drawer_qpos"][0, 0]) == pytest.approx(0.0, abs=1e-6)


def test_training_ics_reach_past_the_drawer_ranges_and_evaluation_does_not(envs):
    """`training_ics` widens the sampled ranges by the task's `training_margin`; without
    it the same seeds stay in the nominal ranges (where the held-out ICs come from)."""
    from actors.skill_episode import default_config, evaluation_config, task_reset_options

    env, u = envs[DRAWER], envs[DRAWER].unwrapped
    train = default_config(DRAWER, training=True)
    assert train.training_ics and not evaluation_config(train).training_ics
    assert task_reset_options(evaluation_config(train), None) is None
    margin = np.asarray(u.training_margin)
    low = np.array([u.cabinet_x_range[0], u.cabinet_y_range[0], u.cabinet_yaw_range[0]]) - margin
    high = np.array([u.cabinet_x_range[1], u.cabinet_y_range[1], u.cabinet_yaw_range[1]]) + margin
    outside = 0
    for seed in range(40):
        obs, _ = env.reset(seed=seed, options=task_reset_options(train, None))
        x, y, _, yaw = obs["extra"]["cabinet_pose"][0].numpy().astype(float)
        assert np.all(low - 1e-5 <= (x, y, yaw)) and np.all((x, y, yaw) <= high + 1e-5)
        outside += not (u.cabinet_x_range[0] <= x <= u.cabinet_x_range[1]
                        and u.cabinet_y_range[0] <= y <= u.cabinet_y_range[1])
        nominal, _ = env.reset(seed=seed)
        x0, y0 = nominal["extra"]["cabinet_pose"][0, :2].numpy().astype(float)
        assert u.cabinet_x_range[0] <= x0 <= u.cabinet_x_range[1] and u.cabinet_y_range[0] <= y0 <= u.cabinet_y_range[1]
    assert outside >= 8  # 1 - (0.08 * 0.20) / (0.13 * 0.25) = 51% of them, expected
    # an IC given in full is used as it is
    obs, _ = env.reset(seed=0, options=task_reset_options(train, {"initial_condition": {
        "cabinet_xy": [0.54, 0.0], "cabinet_yaw": 0.0}}))
    np.testing.assert_allclose(obs["extra"]["cabinet_pose"][0].numpy()[[0, 1, 3]], [0.54, 0.0, 0.0], atol=1e-5)


# ----------------------------------------------------------------------------- observation noise
def test_obs_noise_std(noisy_env):
    env = noisy_env
    assert env.unwrapped.obs_noise_std == 0.01
    obs, info = env.reset(seed=3)
    samples = []
    for o, inf in [(obs, info)] + hold(env, 50):
        for key in ("x_o", "x_g"):
            assert not torch.equal(o["extra"][key], inf[key]), key
            samples.append((o["extra"][key] - inf[key]).numpy().ravel())
    d = np.concatenate(samples).astype(float)
    assert d.size >= 300
    assert 0.003 <= d.std() <= 0.03, d.std()
    assert abs(d.mean()) < 0.004, d.mean()


def test_obs_without_noise_is_exact(envs):
    env = envs[SIMPLE]
    assert env.unwrapped.obs_noise_std == 0.0
    obs, info = env.reset(seed=3)
    for o, inf in [(obs, info)] + hold(env, 10):
        for key in ("x_o", "x_g"):
            assert torch.equal(o["extra"][key], inf[key]), key


@pytest.mark.parametrize("bad", [-0.01, math.nan, math.inf])
def test_bad_obs_noise_std_raises(bad):
    import gymnasium as gym

    with pytest.raises(ValueError):
        gym.make(SIMPLE, sim_backend="physx_cpu", control_mode="pd_joint_pos", obs_noise_std=bad)


# ----------------------------------------------------------------------------- hand-placed states
@pytest.mark.parametrize("task", [SIMPLE, DIFFICULT])
def test_cube_on_goal_is_success(envs, task):
    env = envs[task]
    ic = {"cube_xy": [0.45, 0.0], "goal_xy": [0.45, 0.0]}
    _, info = env.reset(seed=0, options={"initial_condition": ic})
    assert to_bool(info["success"]) and not to_bool(info["collision"])
    for _, inf in hold(env, 5):
        assert to_bool(inf["success"]) and not to_bool(inf["collision"])


def _press_into_wall(env, tcp_z=0.10):
    """Reset near the wall, then command the TCP 2 cm inside it (at height `tcp_z`); returns
    the step infos."""
    y_face = push.WALL_FACE_Y
    q_start = tcp_down_qpos([0.5, y_face + 0.05, tcp_z], REST_QPOS)
    q_wall = tcp_down_qpos([0.5, y_face - 0.02, tcp_z], q_start)
    ic = {"robot_qpos": q_start, "cube_xy": [0.3, 0.15]}
    _, info = env.reset(seed=0, options={"initial_condition": ic})
    assert not to_bool(info["collision"]), "the reachable start already touches the wall"
    return q_start, [inf for _, inf in hold(env, 20, q_wall)]


def test_pressing_into_wall_is_collision_and_latches(envs):
    env = envs[SIMPLE]
    q_start, infos = _press_into_wall(env)
    assert to_bool(infos[-1]["collision"]) and to_bool(infos[-1]["collision_now"])
    assert not to_bool(infos[-1]["success"])
    # Back off: the contact ends, the collision flag stays for the episode.
    infos = [inf for _, inf in hold(env, 15, q_start)]
    assert not to_bool(infos[-1]["collision_now"])
    assert to_bool(infos[-1]["collision"]) and to_bool(infos[-1]["fail"])
    assert not to_bool(infos[-1]["success"])


def test_a_collision_says_whether_an_arm_link_or_only_the_tool_touched(envs):
    env = envs[SIMPLE]
    _, infos = _press_into_wall(env)  # tool0 13 cm above the TCP clears the 18 cm wall
    assert to_bool(infos[-1]["collision_tool"]) and not to_bool(infos[-1]["collision_arm"])
    _, infos = _press_into_wall(env, tcp_z=0.025)  # now the wrist goes in with the tool
    assert to_bool(infos[-1]["collision_arm"]) and not to_bool(infos[-1]["collision_tool"])
    _, info = env.reset(seed=1)
    assert not to_bool(info["collision_arm"]) and not to_bool(info["collision_tool"])


def test_no_collision_carried_over_reset(envs):
    env = envs[SIMPLE]
    _, infos = _press_into_wall(env)
    assert to_bool(infos[-1]["collision"])
    _, info = env.reset(seed=1)  # robot back at rest, far from the wall
    assert not to_bool(info["collision"])


def test_drawer_open_is_success(envs):
    env = envs[DRAWER]
    _, info = env.reset(seed=0, options={"initial_condition": {"drawer_qpos": [0.2]}})
    assert to_bool(info["success"]) and not to_bool(info["collision"])
    assert float(info["drawer_opening"][0]) == pytest.approx(0.2, abs=1e-5)
    for _, inf in hold(env, 5):
        assert to_bool(inf["success"]) and not to_bool(inf["collision"])
    # Just below the threshold is not a success.
    _, info = env.reset(seed=0, options={
        "initial_condition": {"drawer_qpos": [drawer.OPEN_SUCCESS - 0.01]}})
    assert not to_bool(info["success"])


def test_pressing_into_table_is_collision(envs):
    env = envs[DRAWER]
    q_start = tcp_down_qpos([0.3, 0.25, 0.05], REST_QPOS)
    q_table = tcp_down_qpos([0.3, 0.25, -0.02], q_start)
    ic = {"robot_qpos": q_start, "cabinet_xy": [0.55, -0.05], "cabinet_yaw": [0.0],
          "drawer_qpos": [0.2]}  # an open drawer: success unless the robot collides
    _, info = env.reset(seed=0, options={"initial_condition": ic})
    assert not to_bool(info["collision"]) and to_bool(info["success"])
    infos = [inf for _, inf in hold(env, 20, q_table)]
    assert to_bool(infos[-1]["collision"])
    assert not to_bool(infos[-1]["success"])


# ----------------------------------------------------------------------------- demonstrator
def _demo(env, seed):
    env.reset(seed=seed)
    return demo.run_episode(env, seed)


@pytest.mark.parametrize("task", ALL_TASKS)
def test_demonstrator_succeeds(envs, task):
    for seed in (0, 1, 2):
        r = _demo(envs[task], seed)
        assert r["reachable"] and r["success"] and not r["collision"], r


def test_difficult_task_needs_tilt(envs, monkeypatch):
    env = envs[DIFFICULT]
    seeds = range(8)
    tilted = [_demo(env, s) for s in seeds]
    assert all(r["success"] and not r["collision"] for r in tilted), tilted
    monkeypatch.setattr(demo, "DIFFICULT_TILT", 0.0)
    vertical = [_demo(env, s) for s in seeds]
    n_collide = sum(r["collision"] for r in vertical)
    assert n_collide > len(vertical) / 2, vertical
