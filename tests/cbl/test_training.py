"""`cbl train --local` and `cbl eval` end to end, on tiny budgets (learning itself is
measured by the runs in docs/results.md, not here)."""
import csv
import json

import numpy as np
import pytest

import actors  # noqa: F401
import actors.hap_spaces as hap_spaces
from actors.evaluation import evaluate
from cbl.run.launcher import train_local
from cbl_core.run_config import RunConfig
from helpers import REPO
from learner.metrics import METRICS
from cbl_core.errors import CBLError
from cbl_core.checkpoint import load_checkpoint

pytestmark = pytest.mark.slow  # simulator episodes, demonstrations or training: not in make test-fast

TASK = "CBL-CubePushSimple-v0"
EVAL_KEYS = {"task", "method", "episodes", "success_rate", "collision_rate", "violation_rate", "mean_return",
             "success_by_ic"}


@pytest.fixture(autouse=True)
def coarse_roadmap(small_world, monkeypatch):
    """The small world (tests/conftest.py) with a coarse roadmap, so each test takes seconds."""
    monkeypatch.setattr(hap_spaces, "RESOLUTION", 0.1)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    import os
    mp = pytest.MonkeyPatch()
    mp.setenv("CBL_CACHE", str(tmp_path_factory.getbasetemp() / "cbl-cache"))
    mp.setattr("actors.skills.DEMOS", 6)
    run = tmp_path_factory.mktemp("run")
    res = train_local(RunConfig(task=TASK, method="sac-gmm", episodes=12, seed=0, run_dir=str(run), local=True),
                      progress=False, log_every=4, validate_every=6, validate_episodes=2)
    mp.undo()
    assert os.path.isdir(run)
    return run, res


def test_training_writes_metrics_checkpoint_and_curve(trained):
    run, res = trained
    rows = list(csv.DictReader(open(run / "metrics.csv")))
    assert list(rows[0].keys()) == METRICS
    assert [int(r["episodes"]) for r in rows] == [4, 8, 12]
    assert all(0.0 <= float(r["success_rate"]) <= 1.0 for r in rows)
    assert int(rows[-1]["transitions"]) >= 12
    assert (run / "learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert list(run.glob("events.out.tfevents.*"))  # TensorBoard (the setup installs the extra)
    data = load_checkpoint(run / "policy.pt", task=TASK, method="sac-gmm")
    assert {"skill_model", "episode_config", "sac_config", "sac", "actor_best", "counters"} <= set(data)
    assert data["selection"]["episode"] in (6, 12)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["episodes"] == 12 and summary["transitions"] == data["counters"]["transitions"]


def test_eval_uses_the_checkpoint_alone(trained):
    run, _ = trained
    res = evaluate(TASK, "sac-gmm", run / "policy.pt", episodes=2, seed=3)
    assert set(res) == EVAL_KEYS and res["episodes"] == 2
    again = evaluate(TASK, "sac-gmm", run / "policy.pt", episodes=2, seed=3)
    assert again == res  # ICs and policy are deterministic


def test_eval_rejects_wrong_checkpoints(trained):
    run, _ = trained
    with pytest.raises(CBLError, match="CBL-CubePushSimple-v0"):
        evaluate("CBL-DrawerPull-v0", "sac-gmm", run / "policy.pt", episodes=1)
    with pytest.raises(CBLError, match="method"):
        evaluate(TASK, "sac-gmm-hap", run / "policy.pt", episodes=1)
    with pytest.raises(CBLError, match="needs --checkpoint"):
        evaluate(TASK, "sac-gmm", None, episodes=1)


def test_gmm_needs_no_checkpoint_and_never_violates():
    res = evaluate(TASK, "gmm", None, episodes=2, seed=0)
    assert set(res) == EVAL_KEYS and res["violation_rate"] == 0.0


@pytest.mark.parametrize("method", ["sac", "sac-gmm-hap", "sac-gmm-baseline-poses"])
def test_every_learning_method_trains_and_evaluates(method, tmp_path):
    res = train_local(RunConfig(task=TASK, method=method, episodes=2, seed=1, run_dir=str(tmp_path), local=True),
                      progress=False, log_every=1, validate_every=0)
    assert res["episodes"] == 2 and (tmp_path / "policy.pt").is_file()
    ev = evaluate(TASK, method, tmp_path / "policy.pt", episodes=1, seed=0)
    assert set(ev) == EVAL_KEYS and np.isfinite(ev["mean_return"])


COMMITTED_TASKS = {"CBL-DrawerPull-v0", "CBL-CubePushSimple-v0", "CBL-CubePushDifficult-v0"}


def _committed_policies() -> dict:
    found = {p.name.split("-sac-gmm-hap")[0]: p for p in (REPO / "results" / "policies").glob("*-sac-gmm-hap.pt")}
    assert set(found) == COMMITTED_TASKS
    return found


def test_committed_policies_load_and_the_simple_push_evaluates():
    """results/policies/<task>-sac-gmm-hap.pt: each loads as its task's checkpoint and gives
    a finite action; the simple push's runs through cbl eval (all three: the long test below)."""
    from actors.skill_episode import EpisodeConfig, observation_dim
    from cbl_core.checkpoint import policy_from_checkpoint
    from cbl_core.skill_model import SkillModel

    for task, p in _committed_policies().items():
        data = load_checkpoint(p, task=task, method="sac-gmm-hap")
        theta_dim = SkillModel.from_dict(data["skill_model"]).theta_dim()
        obs_dim = observation_dim(EpisodeConfig.from_dict(data["episode_config"]), theta_dim)
        assert (int(data["sac"]["obs_dim"]), int(data["sac"]["act_dim"])) == (obs_dim, theta_dim)
        action = policy_from_checkpoint(data).act(np.zeros(obs_dim, np.float32), deterministic=True)
        assert action.shape == (theta_dim,) and np.all(np.isfinite(action))
    res = evaluate(TASK, "sac-gmm-hap", _committed_policies()[TASK], episodes=1, seed=0)
    assert set(res) == EVAL_KEYS and res["episodes"] == 1


@pytest.mark.long  # ~25 s: three tasks' scenes
def test_committed_policies_evaluate():
    """results/policies/<task>-sac-gmm-hap.pt: usable by cbl eval as they are."""
    for task, p in sorted(_committed_policies().items()):
        res = evaluate(task, "sac-gmm-hap", p, episodes=1, seed=0)
        assert set(res) == EVAL_KEYS and res["episodes"] == 1


def test_the_papers_settings_train_wide_under_the_papers_constraint_and_evaluate_unconstrained(tmp_path):
    """`--settings paper` (issue 29): wide exploration, no action cost or mean pull, the
    paper's constraint in training only; sac-gmm-hap-clearance keeps the tool check."""
    from actors.methods import constraint_for
    from actors.skill_episode import EpisodeConfig, default_config

    res = train_local(RunConfig(task=TASK, method="sac-gmm-hap", episodes=2, seed=1, run_dir=str(tmp_path),
                                local=True, settings="paper"), progress=False, log_every=1, validate_every=0)
    data = load_checkpoint(tmp_path / "policy.pt")
    cfg = EpisodeConfig.from_dict(data["episode_config"])
    assert res["episodes"] == 2 and cfg.constraint_mode == "paper" and not cfg.constrain_evaluation
    assert (cfg.delta.position_bound, cfg.delta.rotation_bound, cfg.action_penalty, cfg.violation_penalty,
            cfg.collision_penalty) == (0.15, 0.8, 0.0, 0.0, 0.0)
    assert data["sac_config"]["mean_reg"] == 0.0
    project = default_config(TASK, training=True)
    assert project.constraint_mode == "clearance" and project.constrain_evaluation and project.action_penalty > 0
    # Training asks the paper's constraint, evaluation none; this project's method checks the tool.
    assert constraint_for(TASK, "sac-gmm-hap", cfg).mode == "paper"
    assert constraint_for(TASK, "sac-gmm-hap", cfg, evaluation=True) is None
    assert constraint_for(TASK, "sac-gmm-hap-clearance", cfg).tool_margin is not None
    assert constraint_for(TASK, "sac-gmm-hap", project, evaluation=True).mode == "clearance"
    assert constraint_for(TASK, "sac-gmm", cfg) is None
    ev = evaluate(TASK, "sac-gmm-hap", tmp_path / "policy.pt", episodes=2, seed=0)
    assert ev["violation_rate"] == 0.0  # nothing to violate at evaluation
    noisy = evaluate(TASK, "sac-gmm-hap", tmp_path / "policy.pt", episodes=2, seed=0, obs_noise=0.005)
    assert set(noisy) == EVAL_KEYS
    with pytest.raises(CBLError, match="noise"):
        evaluate(TASK, "sac-gmm-hap", tmp_path / "policy.pt", episodes=1, obs_noise=-1.0)
