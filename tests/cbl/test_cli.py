"""The `cbl` CLI: kinematics commands and clear one-line errors on bad input."""
import json

import numpy as np
import pytest

from cbl.cli import main
from cbl_core import ur5_kinematics as kin
from helpers import REPO, assert_one_line_error, run_cli, run_main

pytestmark = pytest.mark.slow  # simulator episodes, demonstrations or training: not in make test-fast






def test_fk_json_matches_kinematics(capsys):
    q = [0.1, -1.2, 1.0, -0.5, 1.3, 0.2]
    assert main(["ur5", "fk", "--q", *map(str, q), "--json"]) == 0
    pose = json.loads(capsys.readouterr().out)["pose"]
    np.testing.assert_allclose(pose, kin.fk(np.array(q)), atol=1e-12)


def test_ik_json_solutions_reproduce_pose(capsys):
    q = np.array([0.4, -1.0, 1.2, -1.7, -1.4, 0.3])
    pose = kin.fk(q)
    assert main(["ur5", "ik", "--pose", *map(repr, pose.tolist()), "--json"]) == 0
    sols = np.array(json.loads(capsys.readouterr().out)["solutions"])
    assert 1 <= len(sols) <= 8
    for s in sols:
        dp, dr = kin.pose_distance(kin.fk(s), pose)
        assert dp < 1e-6 and dr < 1e-6
        assert np.all(s >= kin.JOINT_LOWER) and np.all(s <= kin.JOINT_UPPER)
    assert np.min(np.max(np.abs(kin.wrap_angle(sols - q)), axis=1)) < 1e-6


def test_ik_unreachable_is_empty_list(capsys):
    assert main(["ur5", "ik", "--pose", "3", "0", "0.5", "0", "0", "0", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == {"solutions": []}


@pytest.mark.parametrize("args", [
    ["ur5", "ik", "--pose", "nan", "0", "0", "0", "0", "0", "--json"],
    ["ur5", "fk", "--q", "0", "0", "inf", "0", "0", "0"],
    ["ur5", "fk", "--q", "0", "0", "4", "0", "0", "0"],  # elbow beyond +-pi
    ["ur5", "fk", "--q", "0", "0"],
    ["bench", "robot", "--seconds", "0"],
    ["bench", "robot", "--trials", "-1"],
    ["bench", "scale", "--actors", "0,8"],
    ["bench", "scale", "--actors", "eight"],
    ["bench", "scale", "--via", "mesh"],
    ["bench", "scale", "--seconds", "-1"],
    ["render", "--task", "CBL-NoSuchTask-v0", "--out", "x.png"],
    ["demos", "--task", "CBL-CubePushSimple-v0", "--seed", "-3", "--out", "d"],
    ["demos", "--task", "CBL-CubePushSimple-v0", "--seed", "abc", "--out", "d"],
    ["demos", "--task", "CBL-CubePushSimple-v0", "--num", "0", "--out", "d"],
    ["eval", "--task", "CBL-CubePushSimple-v0", "--method", "dqn"],
    ["eval", "--task", "CBL-CubePushSimple-v0", "--method", "sac-gmm"],  # needs --checkpoint
    ["eval", "--task", "CBL-CubePushSimple-v0", "--method", "sac-gmm", "--checkpoint", "missing.pt"],
    ["train", "--task", "CBL-CubePushSimple-v0", "--method", "sac-gmm", "--run-dir", "r"],  # no budget
    ["train", "--task", "CBL-CubePushSimple-v0", "--method", "sac-gmm", "--run-dir", "r", "--budget-seconds", "-5"],
    ["train", "--task", "CBL-CubePushSimple-v0", "--method", "sac-gmm", "--run-dir", "r", "--budget-seconds", "9",
     "--listen", "tcp/127.0.0.1:70000"],
    ["learner", "--task", "CBL-CubePushSimple-v0", "--method", "gmm", "--run-dir", "r", "--budget-seconds", "5"],
    ["learner", "--resume", "no-such-run", "--budget-seconds", "5"],
    ["learner", "--task", "CBL-CubePushSimple-v0", "--method", "sac-gmm", "--run-dir", "r", "--budget-seconds",
     "5", "--run", "a/b"],
    ["learner", "--task", "CBL-CubePushSimple-v0", "--method", "sac-gmm", "--run-dir", "r", "--budget-seconds",
     "5", "--zenoh-config", "missing.json5"],
    ["train", "--task", "CBL-CubePushSimple-v0", "--method", "sac-gmm", "--run-dir", "r", "--budget-seconds", "9",
     "--broadcast-every", "0"],
    ["actors", "--connect", "foo"],
    ["actors", "--connect", "tcp/127.0.0.1:9", "--num", "0"],
    ["actors", "--connect", "tcp/127.0.0.1:9", "--wait", "2"],  # nobody answers
    ["status", "--connect", "tcp/127.0.0.1:9", "--timeout", "1"],  # no live run
    ["router", "--listen", "carrier-pigeon/somewhere"],
    ["train", "--task", "CBL-CubePushSimple-v0", "--method", "sac-gmm", "--run-dir", "r", "--settings", "wide"],
    ["experiment", "table1", "--out", "t1", "--settings", "paper-ish"],
    ["train", "--resume", "r", "--settings", "paper"],  # a resumed run keeps its own settings
])
def test_bad_values_give_one_line(args, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # relative paths ("r", "d") land here, never in the checkout
    assert_one_line_error(*run_main(*args)[::2])


@pytest.mark.parametrize("args", [
    ["demos", "--task", "CBL-CubePushSimple-v0", "--seed", "abc", "--out", "d"],  # the parser
    ["eval", "--task", "CBL-CubePushSimple-v0", "--method", "sac-gmm", "--checkpoint", "missing.pt"],  # a handler
    ["router", "--listen", "carrier-pigeon/somewhere"],  # Zenoh's own error
])
def test_bad_values_give_one_line_through_the_console_entry_point(args):
    """What a user sees: `python -m cbl` in a process of its own, no traceback."""
    assert_one_line_error(*run_cli(*args)[::2])


def test_missing_and_corrupt_demonstrations(tmp_path):
    rc, _, err = run_main("replay", "--traj", str(tmp_path / "nope"), "--out", str(tmp_path / "a.gif"))
    assert_one_line_error(rc, err)
    assert "not found" in err
    (tmp_path / "trajectory.h5").write_bytes(b"not an hdf5 file")
    (tmp_path / "trajectory.json").write_text("{ broken json")
    rc, _, err = run_main("replay", "--traj", str(tmp_path), "--out", str(tmp_path / "a.gif"))
    assert_one_line_error(rc, err)
    assert not (tmp_path / "a.gif").exists()
    assert not list(tmp_path.glob(".*partial*"))


def test_bad_zenoh_config_file(tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    rc, _, err = run_main("status", "--connect", "tcp/127.0.0.1:9", "--zenoh-config", str(bad))
    assert_one_line_error(rc, err)
    assert "bad Zenoh config" in err


def test_render_rejects_wrong_suffix(tmp_path):
    rc, _, err = run_main("render", "--task", "CBL-CubePushSimple-v0", "--out", str(tmp_path / "x.txt"))
    assert_one_line_error(rc, err)


def test_help_on_every_subcommand():
    for args in (["--help"], ["ur5", "--help"], ["ur5", "fk", "--help"], ["ur5", "ik", "--help"],
                 ["demos", "--help"], ["render", "--help"], ["replay", "--help"],
                 ["bench", "--help"], ["bench", "sim", "--help"], ["learner", "--help"], ["actors", "--help"],
                 ["router", "--help"], ["status", "--help"], ["train", "--help"],
                 ["aruco", "--help"], ["aruco", "detect", "--help"]):
        with pytest.raises(SystemExit) as e:
            main(args)
        assert e.value.code == 0


def test_deploy_zenoh_configs_parse():
    """Every role's config in deploy/zenoh opens as a Zenoh config, keeping its own mode."""
    import json
    from cbl_core.zenoh_session import zenoh_config

    files = sorted(REPO.glob("deploy/zenoh/*.json5"))
    assert {f.stem for f in files} >= {"learner", "actor", "router"}
    for f in files:
        cfg = zenoh_config(config_file=str(f), connect=["tcp/127.0.0.1:7447"])
        assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(zenoh_config(config_file=str(files[[f.stem for f in files].index("router")])).get_json("mode")) == "router"


@pytest.mark.parametrize("role", ["train", "learner"])
def test_a_taken_listen_gives_one_line(role, tmp_path):
    """The --listen port is taken: one line that names the option and the endpoint."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        rc, _, err = run_main(role, "--task", "CBL-CubePushSimple-v0", "--method", "sac-gmm", "--run-dir",
                              str(tmp_path / "r"), "--budget-seconds", "5", "--listen", f"tcp/127.0.0.1:{port}",
                              "--json")
    assert_one_line_error(rc, err)
    assert "--listen" in err and f"tcp/127.0.0.1:{port}" in err and "taken" in err


@pytest.mark.long  # ~15-20 s: make test-long (CI)
def test_a_second_run_on_one_host_takes_a_free_port_and_is_found_by_its_directory(tmp_path):
    """The default endpoint is taken: a run's learner (`cbl learner`, as `cbl train` starts
    it, with no actors to wait for) listens on a free port, writes it into the run
    directory, and cbl status --run-dir finds the live run there."""
    import json
    import socket
    import subprocess
    import sys
    import time

    from cbl.run.launcher import DEFAULT_LISTEN

    host, port = DEFAULT_LISTEN[4:].rsplit(":", 1)
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, int(port)))
            s.listen()
        except OSError:
            pass  # something already holds it, which is the case under test too
        run_dir = tmp_path / "second"
        train = subprocess.Popen([sys.executable, "-m", "cbl", "learner", "--task", "CBL-CubePushSimple-v0",
                                  "--method", "sac-gmm", "--run-dir", str(run_dir),
                                  "--budget-seconds", "8", "--eval-episodes", "0", "--json"],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            deadline = time.time() + 60
            while not (run_dir / "endpoint.json").exists() and time.time() < deadline:
                time.sleep(0.2)
            ep = json.loads((run_dir / "endpoint.json").read_text())
            assert ep["run"] == "second" and ep["listen"] != DEFAULT_LISTEN and ep["listen"].startswith("tcp/127.0.0.1:")
            status = None
            while time.time() < deadline:
                rc, out, err = run_main("status", "--run-dir", str(run_dir), "--json", "--timeout", "2")
                if rc == 0 and json.loads(out)["learner_alive"]:
                    status = json.loads(out)
                    break
                time.sleep(1)
            assert status is not None and status["run"] == "second", err
        finally:
            out, err = train.communicate(timeout=180)  # the run ends at its budget
        assert train.returncode == 0, err


def test_a_run_dir_without_an_endpoint_file_gives_one_line(tmp_path):
    rc, _, err = run_main("status", "--run-dir", str(tmp_path / "nothing-here"))
    assert_one_line_error(rc, err)
    assert "endpoint.json" in err
