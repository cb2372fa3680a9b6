"""CBL-CubePushShelf-v0: its initial conditions vary start, direction and distance
independently, its demonstrations push the cube under the board, and only a leaning tool
gets there; the beam over the robot keeps the elbow on the side it starts on."""
import numpy as np
import pytest

import actors.demonstrator as demo
from actors.tasks import cube_push_shelf as shelf

pytestmark = pytest.mark.slow  # simulator episodes

SHELF = "CBL-CubePushShelf-v0"


@pytest.fixture(scope="module")
def env(make_cbl_env):
    return make_cbl_env(SHELF, "pd_joint_pos")


def test_start_direction_and_distance_vary_independently(env):
    rows = []
    for seed in range(40):
        obs, _ = env.reset(seed=seed)
        cube = obs["extra"]["cube_pose"][0, :3].numpy().astype(float)
        goal = obs["extra"]["goal_pos"][0, :2].numpy().astype(float)
        d = goal - cube[:2]
        rows.append([cube[0], cube[1], np.arctan2(d[1], d[0]), np.linalg.norm(d)])
        assert cube[2] == pytest.approx(shelf.CUBE_HALF, abs=1e-4)
    rows = np.asarray(rows)
    ranges = [shelf.CUBE_X_RANGE, shelf.CUBE_Y_RANGE, shelf.PUSH_YAW_RANGE, shelf.PUSH_DISTANCE_RANGE]
    for col, (lo, hi) in zip(rows.T, ranges):
        assert lo - 1e-5 <= col.min() and col.max() <= hi + 1e-5
        assert col.max() - col.min() > 0.7 * (hi - lo), "an IC entry hardly varies"
    corr = np.corrcoef(rows.T)
    assert np.max(np.abs(corr - np.eye(4))) < 0.45, f"IC entries move together: {np.round(corr, 2)}"
    assert (rows[:, 0] + rows[:, 3] * np.cos(rows[:, 2]) > shelf.SHELF_FRONT_X).any(), \
        "no IC puts the goal under the board"


def test_explicit_ic_entries_override_the_sampled_ones(env):
    ic = {"cube_xy": [0.58, 0.03], "push_yaw": [0.3], "push_distance": [0.12]}
    obs, _ = env.reset(seed=0, options={"initial_condition": ic})
    goal = obs["extra"]["goal_pos"][0, :2].numpy().astype(float)
    np.testing.assert_allclose(goal, [0.58 + 0.12 * np.cos(0.3), 0.03 + 0.12 * np.sin(0.3)], atol=1e-5)


def _under_the_board(env, seed):
    ic = {"cube_xy": [0.60, 0.0], "push_yaw": [0.0], "push_distance": [0.2]}
    env.reset(seed=seed, options={"initial_condition": ic})
    targets, reachable = demo.joint_targets(env, demo.plan(env))
    info = {}
    for q in targets:
        _, _, _, _, info = env.step(q.astype(np.float32))
    return reachable, info


def test_a_leaning_tool_pushes_the_cube_under_the_board_and_an_upright_one_strikes_it(env, monkeypatch):
    reachable, info = _under_the_board(env, 0)
    cube = env.unwrapped.cube.pose.p[0].numpy()
    assert reachable and bool(info["success"][0]) and not bool(info["collision"][0])
    assert cube[0] > shelf.SHELF_FRONT_X + 0.03, "the goal is not under the board"
    monkeypatch.setattr(demo, "SHELF_PITCH", 0.0)
    _, info = _under_the_board(env, 0)
    assert bool(info["collision"][0]) and not bool(info["success"][0])


def test_the_beam_leaves_room_for_the_start_posture_and_not_for_the_rest_keyframe(env):
    """The elbow clears the beam in the task's start posture (elbow in front of the
    shoulder); the agent's rest keyframe, the other tasks' start, stands its upper arm
    up under it. Every reset starts in the former, and the demonstration from it is
    free of the beam (test above), one from the rest keyframe is not."""
    from actors.ur5_agent import REST_QPOS
    from cbl_core.ur5_collision import Box, UR5CollisionModel

    model, beam = UR5CollisionModel(), [Box("beam", shelf.BEAM_CENTRE, shelf.BEAM_HALF)]
    start, rest = np.asarray(shelf.START_QPOS), np.asarray(REST_QPOS)
    assert model.in_collision(np.stack([start, rest]), beam).tolist() == [False, True]
    env.reset(seed=3)
    assert np.allclose(env.unwrapped.agent.robot.get_qpos()[0].numpy(), start, atol=0.011)
    env.reset(seed=3, options={"initial_condition": {"robot_qpos": rest.tolist()}})
    targets, _ = demo.joint_targets(env, demo.plan(env))
    for q in targets:
        _, _, _, _, info = env.step(q.astype(np.float32))
    assert bool(info["collision"][0])


def test_the_demonstrations_show_the_nominal_push_whatever_their_seed(env):
    """Demonstrations fix the task's `demonstration_ic` (the cube mid-range, pushed straight
    over DEMONSTRATED_DISTANCE); the refinement, not the mixture, adapts the push."""
    goals = []
    for seed in (3, 11):
        result = demo.run_episode(env, seed)
        start, goal = env.unwrapped.push_plan()
        assert result["success"] and not result["collision"]
        np.testing.assert_allclose(start, [np.mean(shelf.CUBE_X_RANGE), np.mean(shelf.CUBE_Y_RANGE)], atol=1e-6)
        goals.append(goal)
    np.testing.assert_allclose(goals[0], goals[1], atol=1e-6)
    np.testing.assert_allclose(goals[0] - start, [shelf.DEMONSTRATED_DISTANCE, 0.0], atol=1e-6)


def test_the_push_frame_reference_turns_and_stretches_the_skill_where_the_gmm_cannot():
    """The shelf's K (9) lets delta theta on the means carry the nominal push into each IC's
    frame: the hand-written reference, under the paper's bounds, succeeds where the GMM's
    one push does not (docs/results.md measures both on 20 ICs)."""
    from actors.evaluation import evaluate, evaluate_reference
    from actors.skills import skill_k

    assert skill_k(SHELF) == 9 and skill_k("CBL-CubePushSimple-v0") == 5
    ref = evaluate_reference(SHELF, 4, 99, settings="paper")
    gmm = evaluate(SHELF, "gmm", episodes=4, seed=99)
    assert ref["success_rate"] >= 0.75 and ref["collision_rate"] == 0.0, ref
    assert gmm["success_rate"] <= 0.25, gmm


def test_the_refinement_policy_standardises_x_goal_with_x_o_and_x_g():
    from cbl.run.launcher import make_run_config
    from cbl_core.run_config import RunConfig

    _, sac = make_run_config(RunConfig(task=SHELF, method="sac-gmm", settings="paper"), progress=False)
    assert sac.standardize_dims == 9  # x_o, x_g, x_goal; the progress features keep their scale
    _, sac = make_run_config(RunConfig(task="CBL-CubePushSimple-v0", method="sac-gmm"), progress=False)
    assert sac.standardize_dims == 6
