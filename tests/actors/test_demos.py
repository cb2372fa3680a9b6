"""Demonstrations: recorded in ManiSkill's trajectory format, reloadable with ManiSkill's
own utilities, and never left half-written."""
import json

import h5py
import numpy as np
import pytest

import actors  # noqa: F401
from actors import demo_recording, demonstrator
from actors.envs import make_env
from cbl_core import ur5_kinematics as kin
from cbl_core.errors import CBLError
from mani_skill.trajectory.utils import index_dict
from mani_skill.utils.io_utils import load_json

pytestmark = pytest.mark.slow  # simulator episodes, demonstrations or training: not in make test-fast

TASK = "CBL-CubePushSimple-v0"


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos")
    res = demo_recording.record_demos(TASK, num=2, seed=5, out_dir=out, progress=False)
    assert res["saved"] == 2 and res["success_rate"] == 1.0
    return out


def test_files_are_maniskill_trajectories(demo_dir):
    meta = load_json(str(demo_dir / "trajectory.json"))
    assert meta["env_info"]["env_id"] == TASK
    assert [e["episode_seed"] for e in meta["episodes"]] == [5, 6]
    assert all(e["success"] for e in meta["episodes"])
    with h5py.File(demo_dir / "trajectory.h5", "r") as f:
        assert set(f.keys()) == {"traj_0", "traj_1"}
        assert {"actions", "env_states", "obs", "success"} <= set(f["traj_0"].keys())
    assert not list(demo_dir.glob(".partial-*"))


def test_states_reload_into_the_env_and_end_in_success(demo_dir):
    """Set the recorded final state with ManiSkill's state API: the task reports success."""
    env = make_env(TASK)
    env.reset(seed=5)
    with h5py.File(demo_dir / "trajectory.h5", "r") as f:
        states = _to_dict(f["traj_0"]["env_states"])
    n = len(states["articulations"]["ur5_pusher"])
    env.unwrapped.set_state_dict(index_dict(states, n - 1))
    assert bool(env.unwrapped._task_success()[0])
    env.unwrapped.set_state_dict(index_dict(states, 0))
    assert not bool(env.unwrapped._task_success()[0])
    env.close()


def _to_dict(group):
    return {k: _to_dict(v) if isinstance(v, h5py.Group) else np.asarray(v) for k, v in group.items()}


def test_load_demos_gives_pose_trajectories(demo_dir):
    task, demos = demo_recording.load_demos(demo_dir)
    assert task == TASK and len(demos) == 2
    for d in demos:
        assert d.qpos.shape == d.tool0_poses.shape and d.qpos.shape[1] == 6
        assert len(d.actions) == len(d.qpos) - 1
        np.testing.assert_allclose(d.tool0_poses, kin.fk(d.qpos))
        # The pusher ends near the goal, 15 cm further along +x than it started pushing.
        assert d.tool0_poses[:, 0].max() - d.tool0_poses[0, 0] > 0.1


def test_interrupted_recording_leaves_previous_files_intact(tmp_path, monkeypatch):
    out = tmp_path / "d"
    demo_recording.record_demos(TASK, num=1, seed=0, out_dir=out, progress=False)
    before = (out / "trajectory.h5").read_bytes(), (out / "trajectory.json").read_bytes()
    calls = {"n": 0}
    real = demonstrator.run_episode

    def crash_on_second(env, seed):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(env, seed)

    monkeypatch.setattr(demonstrator, "run_episode", crash_on_second)
    with pytest.raises(KeyboardInterrupt):
        demo_recording.record_demos(TASK, num=3, seed=10, out_dir=out, progress=False)
    assert ((out / "trajectory.h5").read_bytes(), (out / "trajectory.json").read_bytes()) == before
    assert sorted(p.name for p in out.iterdir()) == ["trajectory.h5", "trajectory.json"]


def test_failed_demonstrations_are_counted_not_saved(tmp_path, monkeypatch):
    real = demonstrator.run_episode

    def fail_odd_seeds(env, seed):
        r = real(env, seed)
        if seed % 2:
            r["success"], r["collision"] = False, True
        return r

    monkeypatch.setattr(demonstrator, "run_episode", fail_odd_seeds)
    res = demo_recording.record_demos(TASK, num=2, seed=0, out_dir=tmp_path, progress=False)
    assert res["saved"] == 2 and res["attempts"] == 3 and res["collided"] == 1
    meta = json.loads((tmp_path / "trajectory.json").read_text())
    assert [e["episode_seed"] for e in meta["episodes"]] == [0, 2]


def test_foreign_json_is_rejected(tmp_path):
    (tmp_path / "trajectory.h5").write_bytes(b"")
    (tmp_path / "trajectory.json").write_text(json.dumps({"env_info": {"env_id": "PushCube-v1"},
                                                         "episodes": [{"episode_id": 0}]}))
    with pytest.raises(CBLError, match="not a CBL demonstration set"):
        demo_recording.load_demos(tmp_path)
