"""The typed run configuration: a run file round-trips, flags override it, bad settings are
one line, and the CLI's flags take their help and defaults from it."""
import dataclasses

import pytest

from cbl_core.errors import CBLError
from cbl_core.run_config import RunConfig, check_endpoint, field_docs
from helpers import run_main

TASK = "CBL-CubePushSimple-v0"


def test_every_field_has_a_docstring_and_the_toml_reads_back(tmp_path):
    docs = field_docs()
    assert set(docs) == {f.name for f in dataclasses.fields(RunConfig)}
    assert all(len(d) > 10 for d in docs.values())
    config = RunConfig(task=TASK, method="sac-gmm-hap", run_dir="runs/x y", seed=7, settings="paper",
                       budget_seconds=12.5, listen="tcp/127.0.0.1:7448", max_message_bytes=8 * 2**20)
    path = tmp_path / "run.toml"
    path.write_text(config.to_toml())
    assert RunConfig.load(path) == config
    assert RunConfig.load(path, {"seed": 9}).seed == 9  # a flag given overrides the file
    assert RunConfig.from_dict(config.to_dict()) == config  # the wire's dict


@pytest.mark.parametrize("data, match", [
    ({"bogus": 1}, "unknown setting 'bogus'"),
    ({"seed": "3"}, "seed must be an int"),
    ({"seed": True}, "seed must be an int"),
    ({"local": 1}, "local must be a bool"),
    ({"seed": -1}, "seed must be in"),
    ({"budget_episodes": 0}, "budget_episodes must be at least 1"),
    ({"budget_seconds": float("inf")}, "budget_seconds must be positive"),
    ({"max_message_bytes": 1000}, "max_message_bytes must be at least"),
    ({"task": "CBL-Nope-v0"}, "task 'CBL-Nope-v0' is not one of"),
    ({"settings": "fast"}, "settings 'fast' is not one of"),
    ({"listen": "tcp/host:99999"}, "listen: bad port"),
])
def test_bad_settings_are_one_line_naming_the_source(data, match):
    with pytest.raises(CBLError, match=match) as e:
        RunConfig.from_dict(data, "run.toml")
    assert str(e.value).startswith("run.toml: ") and "\n" not in str(e.value)


def test_requirements_and_endpoints():
    with pytest.raises(CBLError, match="missing --task, --method, --run-dir"):
        RunConfig().require_run()
    with pytest.raises(CBLError, match="give a budget"):
        RunConfig(task=TASK, method="sac", run_dir="r").require_budget()
    assert check_endpoint("tcp/[::1]:7447") == "tcp/[::1]:7447"
    with pytest.raises(CBLError, match="bad Zenoh endpoint"):
        check_endpoint("http/localhost:80")


def test_cbl_train_reads_a_run_file_and_flags_override_it(tmp_path):
    path = tmp_path / "run.toml"
    rc, out, err = run_main("train", "--task", TASK, "--method", "sac-gmm", "--run-dir", tmp_path / "r",
                            "--budget-episodes", 40, "--max-message-mb", 8, "--print-config")
    assert rc == 0 and err == ""
    path.write_text(out)
    printed = RunConfig.load(path)
    assert (printed.budget_episodes, printed.max_message_bytes, printed.broadcast_every) == (40, 8 * 2**20, 50)
    rc, out, _ = run_main("train", "--config", path, "--seed", 3, "--settings", "paper", "--print-config")
    (tmp_path / "again.toml").write_text(out)
    again = RunConfig.load(tmp_path / "again.toml")
    assert rc == 0 and again == printed.replace(seed=3, settings="paper")
    (tmp_path / "bad.toml").write_text("seed = [\n")
    rc, _, err = run_main("train", "--config", tmp_path / "bad.toml")
    assert rc == 2 and "is not TOML" in err and err.count("\n") == 1
    (tmp_path / "typo.toml").write_text("budget_episode = 4\n")
    rc, _, err = run_main("train", "--config", tmp_path / "typo.toml")
    assert rc == 2 and "unknown setting 'budget_episode'" in err


def test_the_learner_takes_the_same_run_file(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text(RunConfig(task=TASK, method="sac-gmm", run_dir=str(tmp_path / "r"), budget_updates=100).to_toml())
    rc, out, err = run_main("learner", "--config", path, "--print-config")
    assert rc == 0 and "budget_updates = 100" in out
    path.write_text(RunConfig(task=TASK, method="sac-gmm", run_dir=str(tmp_path / "r")).to_toml())
    rc, _, err = run_main("learner", "--config", path)
    assert rc == 2 and "give a budget" in err
