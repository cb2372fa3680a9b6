"""The distributed actor-learner on real Zenoh sessions over loopback: two actor processes
and a learner for a short budget."""
import csv

import pytest

from cbl.launcher import train_distributed
from learner.checkpoint import load_checkpoint
from helpers import free_port

TASK = "CBL-CubePushSimple-v0"




@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("dist")
    res = train_distributed(TASK, "sac-gmm", 2, out, budget_seconds=35,
                            listen=f"tcp/127.0.0.1:{free_port()}", progress=False, report_every=1.0)
    return out, res


def test_transitions_arrive_and_weights_rise(run):
    out, res = run
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    assert list(rows[0]) == ["time", "episodes", "success_rate", "transitions", "updates", "weights_version",
                             "policy_lag_mean", "rejected_messages", "actor_restarts"]
    assert res["transitions"] > 100 and res["episodes"] > 30
    assert res["updates"] > 0 and res["weights_version"] >= 1
    assert res["rejected_messages"] == 0 and res["actor_restarts"] == 0
    # Actors acted with broadcast weights: some transition came from a version > 0, so a
    # finite policy lag was recorded after the first broadcast.
    lags = [float(r["policy_lag_mean"]) for r in rows if r["policy_lag_mean"] not in ("", "nan")]
    assert lags and min(lags) >= 0


def test_checkpoint_holds_the_trained_policy(run):
    out, res = run
    data = load_checkpoint(out / "policy.pt", task=TASK, method="sac-gmm")
    assert data["counters"]["updates"] == res["updates"] and data["sac"]["updates"] == res["updates"]


def test_sigkilled_actor_is_restarted_and_training_goes_on(tmp_path):
    import json
    import os
    import signal
    import threading
    import time

    out = {}

    def go():
        out["res"] = train_distributed(TASK, "sac-gmm", 2, tmp_path, budget_seconds=40,
                                       listen=f"tcp/127.0.0.1:{free_port()}", progress=False, report_every=1.0)

    t = threading.Thread(target=go)
    t.start()
    pids = tmp_path / "actors.json"
    deadline = time.time() + 30
    while time.time() < deadline:  # wait until both actors are producing
        rows = list(csv.DictReader(open(tmp_path / "metrics.csv"))) if (tmp_path / "metrics.csv").exists() else []
        if pids.exists() and rows and int(rows[-1]["episodes"]) >= 10:
            break
        time.sleep(0.5)
    victim = json.loads(pids.read_text())["actor0"]
    os.kill(victim, signal.SIGKILL)
    killed_at = time.time()
    t.join(timeout=120)
    res = out["res"]
    assert res["actor_restarts"] >= 1
    assert "actor0r1" in json.loads(pids.read_text())
    rows = list(csv.DictReader(open(tmp_path / "metrics.csv")))
    # The learner kept training after the kill: updates and episodes still rose.
    t_kill = killed_at - (time.time() - float(rows[-1]["time"]))  # launcher clock, roughly
    before = [r for r in rows if float(r["time"]) <= t_kill]
    assert before and int(rows[-1]["updates"]) > int(before[-1]["updates"])
    assert int(rows[-1]["episodes"]) > int(before[-1]["episodes"])


def test_resume_keeps_replay_and_version(tmp_path):
    port = free_port()
    first = train_distributed(TASK, "sac-gmm", 1, tmp_path, budget_seconds=25,
                              listen=f"tcp/127.0.0.1:{port}", progress=False, report_every=1.0)
    data = load_checkpoint(tmp_path / "policy.pt")
    assert int(data["replay"]["size"]) == first["transitions"] > 0
    second = train_distributed(TASK, "sac-gmm", 1, tmp_path, budget_seconds=15, resume=True,
                               listen=f"tcp/127.0.0.1:{port}", progress=False, report_every=1.0)
    assert second["transitions"] >= first["transitions"]  # replay kept, then grew
    assert second["weights_version"] > first["weights_version"]
    assert second["updates"] >= first["updates"] and second["episodes"] >= first["episodes"]
    rows = list(csv.DictReader(open(tmp_path / "metrics.csv")))  # appended, one header
    assert int(rows[-1]["transitions"]) >= first["transitions"]
