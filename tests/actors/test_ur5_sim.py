"""The simulated UR5 agrees with cbl_core: URDF, forward kinematics, limits, IK controller."""
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import torch

from cbl_core import ur5_kinematics as kin
from cbl_core import ur5_model
from cbl_core.ur5_model import TCP_OFFSET
from actors.sapien_handles import entities

pytestmark = pytest.mark.slow  # simulator episodes, demonstrations or training: not in make test-fast

TASK = "CBL-CubePushSimple-v0"


def quat_wxyz_to_matrix(q):
    """Independent of the package's helpers: unit wxyz quaternion -> 3x3 rotation."""
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def link_matrix(link):
    """Sim link pose (single env) -> 4x4 homogeneous transform."""
    pose = link.pose
    T = np.eye(4)
    T[:3, :3] = quat_wxyz_to_matrix(pose.q[0].cpu().numpy())
    T[:3, 3] = pose.p[0].cpu().numpy()
    return T


def qpos(env):
    return env.unwrapped.agent.robot.get_qpos()[0].cpu().numpy().astype(np.float64)


@pytest.fixture(scope="module")
def env(make_cbl_env):
    return make_cbl_env(TASK, "pd_joint_pos")


@pytest.fixture(scope="module")
def ik_env(make_cbl_env):
    return make_cbl_env(TASK, "pd_ee_pose_ik")


# ----------------------------------------------------------------------------- URDF
def test_committed_urdf_matches_generator():
    committed = Path(ur5_model.__file__).parent / "assets" / "ur5_pusher.urdf"
    assert committed.read_text(encoding="utf-8") == ur5_model.urdf_text(), \
        "cbl_core/assets/ur5_pusher.urdf is stale: regenerate it from ur5_model.urdf_text()"


def test_urdf_joint_limits_match_constants():
    root = ET.parse(Path(ur5_model.__file__).parent / "assets" / "ur5_pusher.urdf").getroot()
    joints = {j.get("name"): j for j in root.findall("joint") if j.get("type") == "revolute"}
    assert list(joints) == list(kin.JOINT_NAMES)
    for i, name in enumerate(kin.JOINT_NAMES):
        lim = joints[name].find("limit")
        assert float(lim.get("lower")) == pytest.approx(kin.JOINT_LOWER[i], abs=1e-8)
        assert float(lim.get("upper")) == pytest.approx(kin.JOINT_UPPER[i], abs=1e-8)
        assert float(lim.get("effort")) == pytest.approx(kin.JOINT_EFFORT_LIMIT[i], rel=1e-6)
        assert float(lim.get("velocity")) == pytest.approx(kin.JOINT_VELOCITY_LIMIT[i], abs=1e-8)


# ----------------------------------------------------------------------------- FK vs sim
def test_fk_matches_sim_tool0_and_tcp(env):
    env.reset(seed=0)
    robot = env.unwrapped.agent.robot
    agent = env.unwrapped.agent
    rng = np.random.default_rng(1234)
    try:
        for _ in range(20):
            q = rng.uniform(kin.JOINT_LOWER, kin.JOINT_UPPER).astype(np.float32)
            robot.set_qpos(torch.as_tensor(q[None]))
            q64 = q.astype(np.float64)  # FK of exactly what the sim got
            np.testing.assert_allclose(qpos(env), q64, atol=1e-6)
            T_fk = kin.fk_matrix(q64)
            dp, dr = kin.pose_distance(link_matrix(agent.flange), T_fk)
            assert dp < 1e-5 and dr < 1e-4, (q, dp, dr)
            T_tcp = T_fk.copy()
            T_tcp[:3, 3] = T_fk[:3, :3] @ TCP_OFFSET + T_fk[:3, 3]
            dp, dr = kin.pose_distance(link_matrix(agent.tcp), T_tcp)
            assert dp < 1e-5 and dr < 1e-4, (q, dp, dr)
    finally:
        env.reset(seed=0)


def test_sim_joint_order_limits_and_effort(env, ik_env):
    for e in (env, ik_env):
        e.reset(seed=0)
        robot = e.unwrapped.agent.robot
        joints = robot.get_active_joints()
        assert [j.name for j in joints] == list(kin.JOINT_NAMES)
        lim = robot.get_qlimits()[0].cpu().numpy().astype(np.float64)
        np.testing.assert_allclose(lim[:, 0], kin.JOINT_LOWER, atol=1e-6)
        np.testing.assert_allclose(lim[:, 1], kin.JOINT_UPPER, atol=1e-6)
        for i, j in enumerate(joints):
            px = entities(j)[0]
            np.testing.assert_allclose(np.ravel(px.get_limits()), [kin.JOINT_LOWER[i], kin.JOINT_UPPER[i]],
                                       atol=1e-6)
            # SAPIEN ignores the URDF effort; the controllers' drives apply it.
            assert px.force_limit == pytest.approx(kin.JOINT_EFFORT_LIMIT[i], rel=1e-6)


def test_sim_joint_velocity_limit(env):
    env.reset(seed=0)
    for i, j in enumerate(env.unwrapped.agent.robot.get_active_joints()):
        assert entities(j)[0].get_max_velocity() == pytest.approx(kin.JOINT_VELOCITY_LIMIT[i], rel=1e-5)


# ----------------------------------------------------------------------------- IK controller
def test_pose_ik_controller_tracks_and_holds_on_unreachable(ik_env):
    env = ik_env
    env.reset(seed=0)
    agent = env.unwrapped.agent
    ctrl = agent.controller.controllers["arm"]
    failures0 = ctrl.ik_failures

    T_goal = kin.fk_matrix(qpos(env))
    T_goal[0, 3] += 0.05
    goal = kin.matrix_to_pose(T_goal).astype(np.float32)
    for _ in range(30):
        env.step(goal)
    dp, dr = kin.pose_distance(link_matrix(agent.flange), T_goal)
    assert dp < 5e-3 and dr < 0.02, (dp, dr)
    assert ctrl.ik_failures == failures0

    q_before = qpos(env)
    bad = goal.copy()
    bad[0] = 3.0
    for _ in range(10):
        _, _, _, _, info = env.step(bad)
    q_after = qpos(env)
    assert np.all(np.isfinite(q_after))
    assert np.max(np.abs(q_after - q_before)) < 1e-2
    assert ctrl.ik_failures > failures0
    # Still holding the last reachable target.
    dp, dr = kin.pose_distance(link_matrix(agent.flange), T_goal)
    assert dp < 5e-3 and dr < 0.02, (dp, dr)
    assert not bool(info["collision"])



def test_tracking_model_predicts_where_the_arm_goes(env):
    # What the constraint checks the tool at (pose_controller.predict_tracking): a joint
    # path in free space, targets moving up to 0.5 rad/s, then held.
    from actors.pose_controller import predict_tracking, tracking_lag

    env.reset(seed=0)
    q0 = qpos(env)
    t = np.arange(1, 41)[:, None] * 0.05
    targets = q0 + 0.12 * np.sin(2.0 * t * np.array([1.0, 1.3, 0.8, 1.6, 2.0, 1.1]))
    targets = np.vstack([targets, np.repeat(targets[-1:], 10, 0)])
    q = []
    for target in targets:
        _, _, _, _, info = env.step(torch.as_tensor(target, dtype=torch.float32))
        q.append(qpos(env))
        assert not bool(info["collision"])
    q = np.array(q)
    err = np.linalg.norm(kin.fk(predict_tracking(targets, q0))[:, :3] - kin.fk(q)[:, :3], axis=1)
    assert np.median(err) < 3e-4 and err.max() < 1e-3, err
    # Taking the commanded poses for the reached ones is at least ten times worse.
    lagless = np.linalg.norm(kin.fk(targets)[:, :3] - kin.fk(q)[:, :3], axis=1)
    assert np.median(lagless) > 10 * np.median(err)
    # Each joint closes the modelled fraction of its error per step (least squares).
    e, dq = targets - np.vstack([q0, q[:-1]]), q - np.vstack([q0, q[:-1]])
    assert np.allclose((e * dq).sum(0) / (e * e).sum(0), tracking_lag(), atol=0.01)
