"""The distributed actor-learner on real Zenoh sessions over loopback: `cbl train` with two
actor processes and a learner process for short budgets, faults injected into a running
system, resume, and the roles started one by one from the CLI through a router."""
import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time

from dataclasses import replace

import msgpack
import numpy as np
import pytest
import torch

from cbl.run.launcher import resumed_config, run_id_for, train_distributed
from cbl_core.run_config import RunConfig
from cbl_core import wire
from cbl_core.zenoh_session import open_session
from helpers import free_port
from cbl_core.checkpoint import load_checkpoint
from learner.configs import sac_config
from learner.metrics import METRICS

pytestmark = pytest.mark.slow  # simulator episodes, demonstrations or training: not in make test-fast

TASK = "CBL-CubePushSimple-v0"


def rows_of(d):
    p = d / "metrics.csv"
    return list(csv.DictReader(open(p))) if p.exists() else []


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("dist")
    # Updates from 64 transitions on (batches of 64): the test is about the pipeline, whatever the machine's load.
    cfg = replace(sac_config("sac-gmm"), learning_starts=64, batch_size=64)
    # Weights every 10 updates, so versions move on however few updates a loaded machine makes.
    # Bounds other than the defaults, to see them reach every role.
    config = RunConfig(task=TASK, method="sac-gmm", run_dir=str(out), actors=2, budget_episodes=40, broadcast_every=10,
                       listen=f"tcp/127.0.0.1:{free_port()}", spool_messages=SPOOL, max_message_bytes=MESSAGE_BYTES)
    res = train_distributed(config, progress=False, sac_config=cfg, validation={"every": 10, "episodes": 5},
                            report_every=1.0)
    return out, res


SPOOL, MESSAGE_BYTES = 777, 5 * 2**20


def test_transitions_arrive_and_weights_rise(run):
    out, res = run
    rows = rows_of(out)
    assert list(rows[0]) == METRICS
    # Floors a starved machine still clears (40 episodes: about 120 transitions on an idle one).
    assert res["transitions"] > 30 and res["episodes"] > 10 and res["actors_seen"] == 2
    assert res["updates"] > 0 and res["weights_version"] >= 2
    assert res["rejected_messages"] == 0 and res["actor_restarts"] == 0
    versions = [int(r["weights_version"]) for r in rows]
    assert versions == sorted(versions) and versions[-1] > versions[0]
    # Actors acted with broadcast weights: lag is measured against the acting version, so a
    # recorded lag of a few versions while the learner is many versions on means they follow.
    lags = [float(r["policy_lag_mean"]) for r in rows if r["policy_lag_mean"] != ""]
    assert lags and min(lags) >= 0 and max(lags) < 5 and max(lags) < versions[-1]


def test_configured_bounds_reach_the_learner_and_every_actor(run):
    out, res = run
    assert res["limits"] == {"replay_capacity": 100_000, "max_message_bytes": MESSAGE_BYTES, "spool_messages": SPOOL,
                             "max_messages_per_s": RunConfig().max_messages_per_s}
    records = [json.loads(p.read_text()) for p in (out / "deliveries").glob("*.json")]
    assert len(records) == 2 and all(r["spool_limit"] == SPOOL and r["dropped"] == 0 for r in records)


def test_checkpoint_holds_the_trained_and_the_selected_policy(run):
    out, res = run
    data = load_checkpoint(out / "policy.pt", task=TASK, method="sac-gmm")
    assert data["counters"]["updates"] == res["updates"] and data["sac"]["updates"] == res["updates"]
    # actor0 validated (every 10 of its episodes) and the learner kept that version's weights.
    assert res["selection"] is not None and "actor_best" in data
    assert set(data["actor_best"]) == set(data["sac"]["actor"])
    # The final weights were validated on the same ICs after the learner stopped; where
    # they did at least as well they are the selected ones.
    final = res["final_validation"]
    assert final["episodes"] == 5 and 0.0 <= final["success"] <= 1.0
    same = all(torch.equal(data["actor_best"][k], data["sac"]["actor"][k]) for k in data["actor_best"])
    if final["selected"]:
        assert same and data["selection"]["episode"] == res["episodes"] == res["selection"]["episode"]
        assert data["selection"]["validation_success"] == final["success"]
    else:
        assert data["selection"]["validation_success"] > final["success"]


@pytest.mark.long  # ~30 s: make test-long (CI), beside the other long cases
def test_resume_keeps_replay_and_version(run, tmp_path):
    out, first = run
    shutil.copytree(out, tmp_path, dirs_exist_ok=True)
    data = load_checkpoint(tmp_path / "policy.pt")
    assert int(data["replay"]["size"]) == first["transitions"] > 0
    capacity = max(64, first["transitions"] // 2)  # a smaller replay: the resume keeps the newest rows
    # A resumed run's episode budget counts the episodes before it too.
    config, checkpoint = resumed_config(RunConfig(actors=1, budget_episodes=first["episodes"] + 15,
                                                  listen=f"tcp/127.0.0.1:{free_port()}", replay_capacity=capacity),
                                        tmp_path)
    second = train_distributed(config, progress=False, checkpoint=checkpoint, report_every=1.0,
                               validation={"every": 10, "episodes": 5})
    assert second["transitions"] > first["transitions"]  # replay kept, then grew
    assert second["limits"]["replay_capacity"] == capacity
    assert int(load_checkpoint(tmp_path / "policy.pt")["replay"]["size"]) == min(capacity, second["transitions"])
    assert second["weights_version"] > first["weights_version"]
    assert second["updates"] > first["updates"] and second["episodes"] > first["episodes"]
    rows = rows_of(tmp_path)  # appended, one header
    assert sum(1 for r in rows if r["time"] == "time") == 0 and int(rows[-1]["transitions"]) == second["transitions"]


def _malformed(run: str, n: int) -> list:
    """n bad payloads of every sort the protocol names."""
    good = dict(run=run, actor_id="evil", stream=1, seq=0, episode_ids=np.zeros(2, np.int64), weights_version=0,
                obs=np.zeros((2, 6), np.float32), actions=np.zeros((2, 35), np.float32),
                rewards=np.zeros(2, np.float32), next_obs=np.zeros((2, 6), np.float32), dones=np.zeros(2, np.float32))
    other_version = dict(msgpack.unpackb(wire.encode("transitions", "evil", **good)), v=99)
    kinds = [b"\xc1 not msgpack", msgpack.packb(other_version, use_bin_type=True),
             wire.encode("transitions", "evil", **dict(good, obs=np.full((2, 6), np.nan, np.float32))),
             wire.encode("transitions", "evil", **dict(good, actions=np.zeros((2, 7), np.float32))),
             wire.encode("transitions", "evil", **dict(good, rewards=np.zeros(2, np.float64) + np.inf)),
             wire.encode("transitions", "evil", **dict(good, dones=np.zeros(3, np.float32))),
             wire.encode("actor_stats", "evil", run=run, actor_id="evil", episodes=1, successes=1, collisions=0,
                         arm_collisions=0, violations=0, branch_switches=0, steps=1, steps_per_s=1.0, paced_s=0.0,
                         weights_version=0, weights_received=0, weights_latency_s=0.0)]
    return [kinds[i % len(kinds)] for i in range(n)]


@pytest.mark.chaos  # ~110 s: with the fault-injection cases (make test-chaos, run by CI)
def test_faults_in_a_running_system(tmp_path):
    """SIGKILL one actor, SIGSTOP the other (its liveliness token lapses with the Zenoh
    lease), and send 1,000 malformed messages on the transition key: both actors are
    restarted, every bad message is counted, and the learner trains on throughout."""
    port = free_port()
    out = {}
    # Updates from 64 transitions on, as in `run`: the learner must be training before the
    # faults, however loaded the machine (the default waits for 400 transitions). 90 s: on a
    # starved host the faults come up to 40 s in, and the stopped actor's lease must lapse
    # and its replacement start before the budget ends.
    cfg = replace(sac_config("sac-gmm"), learning_starts=64, batch_size=64)
    t = threading.Thread(target=lambda: out.update(res=train_distributed(
        RunConfig(task=TASK, method="sac-gmm", run_dir=str(tmp_path), actors=2, budget_seconds=90,
                  listen=f"tcp/127.0.0.1:{port}"), progress=False, report_every=1.0, sac_config=cfg)))
    t.start()
    deadline = time.time() + 40
    while time.time() < deadline and not (rows_of(tmp_path) and int(rows_of(tmp_path)[-1]["episodes"]) >= 10):
        time.sleep(0.5)
    pids = json.loads((tmp_path / "actors.json").read_text())
    fault_time = float(rows_of(tmp_path)[-1]["time"])
    os.kill(pids["actor0"], signal.SIGKILL)
    os.kill(pids["actor1"], signal.SIGSTOP)
    evil = open_session(connect=[f"tcp/127.0.0.1:{port}"])
    import zenoh
    pub = evil.declare_publisher(wire.key(run_id_for(tmp_path), "transitions", "evil"),
                                 congestion_control=zenoh.CongestionControl.BLOCK)
    time.sleep(0.5)
    for payload in _malformed(run_id_for(tmp_path), 1000):
        pub.put(payload)
    evil.close()
    t.join(timeout=180)
    res = out["res"]
    assert res["rejected_messages"] == 1000
    assert res["actor_restarts"] >= 2
    assert {"actor0r1", "actor1r1"} <= set(json.loads((tmp_path / "actors.json").read_text()))
    rows = rows_of(tmp_path)
    before = [r for r in rows if float(r["time"]) <= fault_time][-1]
    assert int(rows[-1]["updates"]) > int(before["updates"]) and int(rows[-1]["episodes"]) > int(before["episodes"])
    # Training went on while the 1000 were counted (rows between the first and last count).
    counting = [r for r in rows if 0 < int(r["rejected_messages"]) ]
    assert counting and int(counting[-1]["updates"]) >= int(counting[0]["updates"])
    assert int(rows[-1]["actor_restarts"]) >= 2


def test_restart_backoff():
    from actors.supervisor import backoff_s

    assert [backoff_s(n) for n in range(1, 8)] == [1, 2, 4, 8, 16, 30, 30]


def _cbl(*args):
    return subprocess.Popen([sys.executable, "-m", "cbl", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


@pytest.mark.chaos  # ~60 s: with the fault-injection cases (make test-chaos), whose router-kill case runs the same roles
def test_roles_on_their_own_through_a_router(tmp_path):
    """cbl router, cbl learner --connect ROUTER, cbl actors --connect ROUTER, cbl status."""
    router_ep, learner_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    router = _cbl("router", "--listen", router_ep, "--seconds", "120")
    time.sleep(1.5)
    learner = _cbl("learner", "--task", TASK, "--method", "sac-gmm", "--run-dir", str(tmp_path / "lr"),
                   "--listen", learner_ep, "--connect", router_ep, "--budget-seconds", "45", "--eval-episodes", "1",
                   "--json")
    actors = _cbl("actors", "--connect", router_ep, "--num", "1", "--id-prefix", "hostA-actor", "--json")
    try:
        status = None
        deadline = time.time() + 60
        while time.time() < deadline:
            time.sleep(2)
            p = subprocess.run([sys.executable, "-m", "cbl", "status", "--connect", router_ep, "--json"],
                               capture_output=True, text=True, timeout=60)
            if p.returncode == 0:
                status = json.loads(p.stdout)
                if status["transitions"] and status["live_actors"] == 1 and status["learner_alive"]:
                    break
        assert status is not None and status["run"] == "lr" and status["learner_alive"]
        assert status["actors"] == ["hostA-actor0"] and status["transitions"] > 0
        assert status["learner_version"] >= 1 and status["rejected_messages"] == 0
        assert set(status["policy_lag"]) == {"min", "mean", "max"}
        lout, lerr = learner.communicate(timeout=150)
        assert learner.returncode == 0, lerr
        res = json.loads(lout)
        assert res["transitions"] > 0 and res["actors_seen"] == 1 and res["evaluation"]["episodes"] == 1
        aout, aerr = actors.communicate(timeout=60)  # the learner's stop ends the actors
        assert actors.returncode == 0, aerr
        assert json.loads(aout) == {"run": "lr", "actors": 1, "restarts": 0}
    finally:
        for p in (learner, actors, router):
            if p.poll() is None:
                p.kill()


@pytest.mark.long  # ~20 s: make test-long (CI)
def test_plain_sac_validates_under_the_papers_settings_without_a_restart(tmp_path):
    """The paper's settings lift the constraint for validation; plain SAC's env has none to
    lift, and its validating actor must neither crash nor be restarted."""
    res = train_distributed(RunConfig(task=TASK, method="sac", run_dir=str(tmp_path), actors=1, budget_episodes=4,
                                      listen=f"tcp/127.0.0.1:{free_port()}", settings="paper"),
                            progress=False, validation={"every": 2, "episodes": 1})
    assert res["actor_restarts"] == 0 and res["actors_seen"] == 1
    assert res["selection"] is not None and res["arm_collisions"] <= res["collisions"]
    assert res["branch_switches"] >= 0


def test_a_learner_that_loses_the_default_endpoint_to_another_run_takes_a_free_one(tmp_path, monkeypatch):
    """Two runs started together both find the default endpoint free; the later learner
    cannot bind it. Where no --listen was given, the run starts again on a free port."""
    import cbl.run.launcher as launcher
    from cbl_core.errors import CBLError

    tried = []

    def learner_and_actors(run, run_config, sac_cfg, run_dir, listen, *args, **kwargs):
        tried.append(listen)
        if len(tried) == 1:
            raise CBLError(f"the learner failed: Zenoh cannot listen on {listen}: the address is taken (another run)")
        return {"episodes": 0, "selection": None}

    monkeypatch.setattr(launcher, "_learner_and_actors", learner_and_actors)
    taken = {"n": 0}

    def announce(run, run_dir, listen, progress=True):  # the default first, then a free port
        taken["n"] += 1
        return launcher.DEFAULT_LISTEN if taken["n"] == 1 else f"tcp/127.0.0.1:{free_port()}"

    monkeypatch.setattr(launcher, "announce_endpoint", announce)
    one = RunConfig(task=TASK, method="sac-gmm", run_dir=str(tmp_path), actors=1, budget_episodes=1)
    assert launcher.train_distributed(one, progress=False)["episodes"] == 0
    assert len(tried) == 2 and tried[0] == launcher.DEFAULT_LISTEN and tried[1] != tried[0]
    tried.clear()
    taken["n"] = 0
    with pytest.raises(CBLError, match="taken"):  # an endpoint the user named is not swapped
        launcher.train_distributed(one.replace(listen=launcher.DEFAULT_LISTEN), progress=False)
    assert len(tried) == 1
