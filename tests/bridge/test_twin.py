"""The twin (a second SAPIEN scene), its rendered camera, perception on its pixels, the sim
mirror and `cbl bridge` on the twin."""
from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from bridge.aruco import detect_markers, pose_matrix, rotation_angle
from bridge.aruco_files import load_markers
from bridge.mirror import SimMirror
from bridge.perception import ScenePerception
from bridge.safety import SafetyLimits, SafetyMonitor
from actors.sapien_handles import entities
from bridge.twin import TABLE_II, TwinDiscrepancy, TwinRobot, TwinWorld
from cbl_core.errors import CBLError

TASK = "CBL-CubePushDifficult-v0"


@pytest.fixture(scope="module")
def world():
    w = TwinWorld(TASK, TABLE_II)
    w.reset(3)
    w.camera()
    yield w
    w.close()


def _marker_set(world, tmp_path):
    path = tmp_path / "M.yaml"
    path.write_text(yaml.safe_dump(world.marker_spec()))
    return load_markers(path)


def test_discrepancies_are_validated():
    for bad in ({"base_offset": (0.01, 0.0)}, {"friction_scale": 0.0}, {"marker_noise": -1.0},
                {"latency_steps": 1.5}, {"object_offset": (np.nan, 0.0)}):
        with pytest.raises(CBLError):
            TwinDiscrepancy(**bad)
    with pytest.raises(CBLError, match="knows the scenes of"):
        TwinWorld("CBL-NoSuchTask-v0")


@pytest.mark.slow  # a SAPIEN scene: not in make test-fast
def test_the_twin_puts_its_discrepancies_on_the_ic(world):
    ic = world.reset(3)
    truth = world.truth()
    # the robot's base stands off the origin, so the scene is shifted in the base frame
    np.testing.assert_allclose(world.body_pose("base")[:3, 3], TABLE_II.base_offset, atol=1e-6)
    np.testing.assert_allclose(truth["object"][:2, 3], np.asarray(ic["cube_xy"]) - TABLE_II.base_offset[:2], atol=2e-3)
    body = entities(world.u.cube)[0].find_component_by_type(__import__("sapien").physx.PhysxRigidDynamicComponent)
    assert body.mass == pytest.approx(world._nominal_mass * TABLE_II.mass_scale, rel=1e-5)
    assert body.collision_shapes[0].physical_material.static_friction == pytest.approx(
        world._nominal_friction[0] * TABLE_II.friction_scale, rel=1e-5)


@pytest.fixture(scope="module")
def marker_camera(world):
    """A second twin camera looking away from the workspace at one 5 cm marker (id 7),
    whose pose in the camera frame each test sets."""
    from bridge.twin_camera import TwinCamera

    where = {"T": np.eye(4)}
    cam = TwinCamera(world.u.scene.sub_scenes[0], {7: (lambda: where["T"], np.eye(4), 0.05, 1.0)},
                     eye=(0.0, 3.0, 1.0), target=(0.0, 5.0, 1.0))
    return cam, where


# The targets are at 0.5 m; at 0.3 m and 1 m the bounds only catch a broken path (measured:
# docs/robot.md). Rendered edges come out a fraction of a pixel inside the black square, as
# through a camera's gamma, so the marker looks smaller and further: the error grows with distance.
@pytest.mark.slow  # a SAPIEN scene: not in make test-fast
@pytest.mark.parametrize("distance, mm, deg", [(0.3, 5.0, 2.0), (0.5, 5.0, 2.0), (1.0, 30.0, 5.0)])
def test_a_5cm_marker_rendered_by_the_twin_is_perceived_within_the_targets(marker_camera, distance, mm, deg):
    """The median error of detection on the rendered pixels, the marker facing the camera
    and tilted up to 30 degrees (targets: 5 mm and 2 degrees at 0.5 m)."""
    cam, where = marker_camera
    T_world_cam = np.linalg.inv(cam.T_cam_world())
    pos_err, rot_err = [], []
    for tilt in (0.0, 15.0, 30.0):
        for axis in ((1, 0, 0), (0, 1, 0)):
            T_cam_marker = pose_matrix(np.radians(tilt) * np.asarray(axis, float), [0.0, 0.0, distance])
            T_cam_marker[:3, :3] = T_cam_marker[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # facing the camera
            where["T"] = T_world_cam @ T_cam_marker
            image, _ = cam.read()
            found = [d for d in detect_markers(image, cam.K, cam.dist, 0.05) if d.id == 7]
            assert found, f"marker not found at {distance} m, tilt {tilt}"
            T = found[0].T_cam_marker
            pos_err.append(1000 * np.linalg.norm(T[:3, 3] - T_cam_marker[:3, 3]))
            rot_err.append(np.degrees(rotation_angle(T[:3, :3], T_cam_marker[:3, :3])))
    print(f"{distance} m: median {np.median(pos_err):.2f} mm, {np.median(rot_err):.2f} deg")
    assert np.median(pos_err) <= mm and np.median(rot_err) <= deg, (pos_err, rot_err)


@pytest.mark.slow  # a SAPIEN scene: not in make test-fast
def test_the_mirror_recovers_the_base_offset_and_the_cube_from_perception(world, tmp_path):
    ic = world.reset(3)
    cam = world.camera()
    perception = ScenePerception(_marker_set(world, tmp_path), cam.K, cam.dist, world.mounts, time_constant=0.0)
    image, stamp = cam.read()
    assert set(perception.update(image, stamp)) >= {"base", "obstacle", "object"}
    mirror = SimMirror(TASK, None, "gmm")
    try:
        got = mirror.scene_ic(perception.bodies(stamp, 0.2), world.qpos())
        # the wall fixes the base: within perception's error (a few mm) of the twin's offset
        assert np.linalg.norm(np.asarray(got["robot_base"][:2]) - TABLE_II.base_offset[:2]) < 0.008
        assert np.linalg.norm(np.asarray(got["cube_xy"]) - ic["cube_xy"]) < 0.012
        obs = mirror.observe(got)
        assert obs.shape == mirror.env.observation_space.shape and np.all(np.isfinite(obs))
    finally:
        mirror.close()


@pytest.mark.slow  # a SAPIEN scene: not in make test-fast
def test_the_drawer_mirror_recovers_the_cabinet_and_the_opening_from_perception(tmp_path):
    """The drawer's layout (bridge.scenes.DrawerScene): the cabinet's place and yaw and the
    drawer's opening, from the rendered markers, for a closed and an opened drawer."""
    import torch

    task = "CBL-DrawerPull-v0"
    world = TwinWorld(task, TABLE_II)
    mirror = SimMirror(task, None, "gmm")
    try:
        markers = _marker_set(world, tmp_path)
        for ic_seed, opening in ((1, 0.0), (2, 0.12)):
            ic = world.reset(ic_seed)
            world.u.cabinet.set_qpos(torch.tensor([[opening]]))
            cam = world.camera()
            perception = ScenePerception(markers, cam.K, cam.dist, world.mounts, time_constant=0.0)
            image, stamp = cam.read()
            assert set(perception.update(image, stamp)) >= {"base", "obstacle", "object"}
            got = mirror.scene_ic(perception.bodies(stamp, 0.2), world.qpos())
            # the scene's frame is the base's: the twin's cabinet, less its base offset
            want = np.asarray(ic["cabinet_xy"]) - TABLE_II.base_offset[:2]
            assert np.linalg.norm(np.asarray(got["cabinet_xy"]) - want) < 0.012, (got, want)
            assert abs(got["cabinet_yaw"] - ic["cabinet_yaw"]) < np.radians(1.5)
            assert abs(got["drawer_qpos"] - opening) < 0.015, got
            assert "robot_base" not in got
            obs = mirror.observe(got)
            assert obs.shape == mirror.env.observation_space.shape and np.all(np.isfinite(obs))
    finally:
        mirror.close()
        world.close()


@pytest.mark.slow  # a SAPIEN scene: not in make test-fast
def test_stale_markers_hold_the_twin_robot_within_one_control_period(world, tmp_path):
    world.reset(4)
    cam = world.camera()
    perception = ScenePerception(_marker_set(world, tmp_path), cam.K, cam.dist, world.mounts)
    with TwinRobot(world) as robot:
        monitor = SafetyMonitor(SafetyLimits(), robot, tmp_path / "run.jsonl", clock=lambda: world.time)
        image, stamp = cam.read()
        perception.update(image, stamp)
        monitor.feed_markers(world.time, perception.ages(world.time))
        pose = robot.tcp_pose()
        assert monitor.command(pose, robot.period)  # fresh markers: it moves
        # no picture for longer than the limit: the next tick holds the robot, at once
        while world.time - stamp <= monitor.limits.marker_max_age:
            monitor.tick(world.time)
            assert monitor.command(pose, robot.period)
        monitor.tick(world.time)
        assert monitor.holding and not monitor.command(pose, robot.period)
        monitor.close()
    kinds = [json.loads(line)["kind"] for line in (tmp_path / "run.jsonl").read_text().splitlines()]
    assert "stop" in kinds and kinds[-1] == "held"


def test_easing_a_batch_starts_where_the_skill_was_heading():
    from actors.methods import make_method_env
    from actors.skill_episode import default_config
    from actors.skills import base_skill_model
    from dataclasses import replace

    env = make_method_env(TASK, "sac-gmm", base_skill_model(TASK), replace(default_config(TASK), junction_steps=15))
    try:
        env.reset(seed=1)
        before = env.refinement.theta.copy()
        env.refinement.apply(np.full(env.action_space.shape, 0.8, np.float32))
        eased = env.junction_poses(1, env.refinement.theta, before)
        old, new = env.batch_poses(1, before), env.batch_poses(1, env.refinement.theta)
        assert np.linalg.norm(eased[0, :3] - old[0, :3]) < 0.1 * np.linalg.norm(new[0, :3] - old[0, :3])
        np.testing.assert_allclose(eased[15:], new[15:])
        steps = np.linalg.norm(np.diff(eased[:, :3], axis=0), axis=1)
        assert steps.max() < np.linalg.norm(new[0, :3] - old[0, :3])  # no jump where the skill changed
    finally:
        env.close()


def test_without_a_checkpoint_the_bridge_takes_the_tasks_committed_policy():
    """(The whole `cbl bridge` on the twin runs in tests/bridge/test_learner_link.py, with --connect.)"""
    from bridge.run import policy_file as _policy_file
    from cbl_core.checkpoint import load_checkpoint

    path = _policy_file(TASK, "sac-gmm-hap", None)
    assert path.name == f"{TASK}-sac-gmm-hap.pt" and load_checkpoint(path, task=TASK)["method"] == "sac-gmm-hap"
    assert _policy_file(TASK, "gmm", None) is None


def test_cbl_bridge_refuses_bad_combinations(tmp_path):
    from cbl.cli import main

    for argv, msg in ((["--robot", "twin", "--camera", "0"], "go together"),
                      (["--robot", "twin", "--camera", "twin", "--checkpoint", str(tmp_path / "none.pt")], "not found"),
                      (["--robot", "ur-rtde://", "--camera", "0"], "ur-rtde://HOST"),
                      (["--robot", "twin", "--camera", "ursim"], "go together"),
                      (["--robot", "ur-rtde://127.0.0.61", "--camera", "ursim"], "no camera server at 127.0.0.61"),
                      (["--robot", "ur-rtde://127.0.0.61", "--camera", "front"], "a camera index, twin or ursim")):
        with pytest.raises(CBLError, match=msg):
            from bridge.run import run_bridge
            a = dict(zip(argv[::2], argv[1::2]))
            run_bridge(TASK, a["--robot"], a["--camera"], checkpoint=a.get("--checkpoint"), episodes=1,
                       run_dir=tmp_path, progress=False)
    assert main(["bridge", "--task", TASK, "--robot", "twin", "--camera", "twin", "--method", "gmm",
                 "--connect", "tcp/127.0.0.1:1"]) != 0  # the GMM has no policy to take from a run


@pytest.mark.slow  # a SAPIEN scene: not in make test-fast
def test_a_tool_marker_that_disagrees_with_the_joints_stops_the_bridge(world, tmp_path):
    """The hand-eye check: with the tool marker 5 cm off where M.yaml's mount says, the
    perceived flange is 5 cm off the joints' flange; the episode ends, and the log says why."""
    from bridge.session import BridgeSession

    cam = world.camera()
    moved = dict(world.mounts)
    local, length, *rest = moved["end_effector"]
    local = np.array(local, float, copy=True)
    local[:3, 3] += [0.05, 0.0, 0.0]
    moved["end_effector"] = (local, length, *rest)
    perception = ScenePerception(_marker_set(world, tmp_path), cam.K, cam.dist, moved)
    mirror = SimMirror(TASK, None, "gmm")
    with TwinRobot(world) as robot:
        monitor = SafetyMonitor(SafetyLimits(), robot, tmp_path / "run.jsonl", clock=lambda: world.time)
        ep = BridgeSession(robot, cam, perception, mirror, monitor, world=world).episode(5)
        monitor.close()
    mirror.close()
    assert ep["ended_by"].startswith("hand-eye") and ep["hand_eye_max_mm"] > 40.0, ep
    assert not ep["success"] and ep["refusals"] == 1
    log = [json.loads(line) for line in (tmp_path / "run.jsonl").read_text().splitlines()]
    assert [line for line in log if line["kind"] == "refused"][0]["reason"].startswith("hand-eye")


@pytest.mark.experiment
def test_cbl_bridge_pulls_the_drawer_on_the_twin(tmp_path):
    """The whole bridge on the drawer's twin, with the Table II discrepancies: the committed
    pi-hat, its few-shot refinement in the mirror set from the markers, every batch through
    the safety monitor."""
    from bridge.run import run_bridge

    report = run_bridge("CBL-DrawerPull-v0", "twin", "twin", episodes=1, refine_episodes=1, run_dir=tmp_path,
                        progress=False)
    ep = report["episodes"][0]
    assert ep["success"] and not ep["collision"] and ep["refusals"] == 0 and ep["watchdog_stops"] == 0, ep
    assert ep["perception_error"]["object"]["median_xy_mm"] < 15.0
    assert (tmp_path / "report.json").is_file() and (tmp_path / "run.jsonl").stat().st_size > 0


@pytest.mark.experiment
def test_the_drawer_pi_hat_holds_past_the_nominal_range():
    """The twin puts the cabinet up to 1.8 cm off its sampled place, past the IC ranges: the
    committed pi-hat, trained on ranges widened by `training_margin`, solves such ICs
    zero-shot with the mirror's eased batches (the pi-hats trained on the ranges alone, at 600
    and 1000 episodes, solve 6 and 7 of these 10)."""
    from pathlib import Path

    from actors.episode_rollout import run_episode
    from bridge.few_shot import FewShotRefiner

    task = "CBL-DrawerPull-v0"
    policy = Path(__file__).resolve().parents[2] / "results" / "policies" / f"{task}-sac-gmm-hap.pt"
    refiner = FewShotRefiner(task, policy, episode_overrides={"junction_steps": 15})
    try:
        sac, rng = refiner.starting_agent(), np.random.default_rng(7)
        ics = [{"cabinet_xy": [rng.uniform(0.485, 0.50), rng.uniform(-0.1, 0.1)],
                "cabinet_yaw": rng.uniform(-0.2, 0.2), "drawer_qpos": 0.0} for _ in range(10)]
        solved = sum(run_episode(refiner.env, 0, lambda o: sac.act(o, True),
                                 options={"initial_condition": ic})["success"] for ic in ics)
    finally:
        refiner.close()
    assert solved >= 9, solved
