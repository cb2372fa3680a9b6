"""The secured profile (docs/security.md): certificates made at test time by `cbl certs`, a
router with mutual TLS and access control (deploy/zenoh/secure/), and real Zenoh sessions
on loopback:
- a peer without the run's certificates gets no weights, and its transitions never reach
  the replay;
- a peer with an actor's certificate cannot publish weights, answer for the learner's
  agent or send acks (what the bridge takes as commands);
- correctly certified peers work: an actor's transitions reach the replay and it gets the
  weights; the bridge gets the learner's agent; `cbl status` sees the run;
- with one certificate per process (`cbl certs --actors N`) and the router rules generated
  for them, an actor's certificate speaks only for its own id: it cannot declare the
  learner's liveliness token or another actor's, nor publish under another actor's id;
- an actor supervisor trusts the learner's presence only from its answers, so a spoofed
  `alive/learner` token (on an open network) does not make it judge its actors;
- 8 actor identities train through the secured router with nothing lost (a chaos-length
  case: 8 actor processes)."""
import json
import time
from pathlib import Path

import numpy as np
import pytest

from actors.actor_process import WeightFollower
from actors.supervisor import ActorSupervisor
from cbl_core import wire
from cbl_core.identity import profile_identity
from cbl_core.delivery import TransitionSender
from cbl_core.errors import CBLError
from cbl_core.transport import ZenohTransport
from cbl_core.zenoh_session import free_port, open_session
from cbl.chaos.harness import TrainRun, split_delivery_audit
from cbl.run.status import query_status
from learner.learner import Learner

from small_learner import CFG, RUN_CONFIG, transitions_message as _transitions
from helpers import run_cli, run_main

pytestmark = pytest.mark.slow


def _wait(cond, seconds=10.0):
    deadline = time.time() + seconds
    while not cond() and time.time() < deadline:
        time.sleep(0.05)
    return cond()


@pytest.fixture(scope="module")
def secured(tmp_path_factory):
    d = tmp_path_factory.mktemp("certs")
    endpoint = f"tls/localhost:{free_port()}"
    rc, out, err = run_cli("certs", "--out", str(d), "--listen", endpoint, "--json")
    assert rc == 0, err
    files = json.loads(out)
    router = open_session(config_file=files["zenoh-router"])
    learner = Learner("sec", RUN_CONFIG, CFG, {"config_file": files["zenoh-learner"]}, broadcast_every=None)
    try:
        yield d, endpoint, files, learner
    finally:
        learner.close()
        router.close()


def test_cbl_certs_refuses_to_overwrite_and_bad_endpoints(secured, tmp_path):
    d = secured[0]
    before = (d / "ca.pem").read_bytes()
    rc, _, err = run_main("certs", "--out", str(d))
    assert rc == 2 and "already holds a CA" in err and (d / "ca.pem").read_bytes() == before
    rc, _, err = run_main("certs", "--out", str(tmp_path / "x"), "--listen", "tcp/0.0.0.0:7447")
    assert rc == 2 and "TLS only" in err and len(err.strip().splitlines()) == 1


def test_a_peer_without_the_certificates_gets_nothing_in_and_nothing_out(secured):
    _, endpoint, _, learner = secured
    port = endpoint.rsplit(":", 1)[1]
    before = learner.replay.inserted
    for connect in (f"tcp/localhost:{port}", endpoint):  # plain TCP, and TLS without a client certificate
        try:
            peer = ZenohTransport(connect=[connect], mode="client")
        except CBLError:
            continue  # refused at the handshake: nothing in, nothing out
        try:
            assert peer.query(wire.key("sec", "weights", "latest"), timeout=2.0) == []
            peer.publisher(wire.key("sec", "transitions", "a0"))(_transitions(4, run="sec"))
            time.sleep(1.0)
        finally:
            peer.close()
    learner.ingest()
    assert learner.replay.inserted == before


def test_an_actors_certificate_publishes_transitions_and_nothing_of_the_learners(secured):
    _, _, files, learner = secured
    actor = ZenohTransport(config_file=files["zenoh-actor"])
    evil = ZenohTransport(config_file=files["zenoh-actor"])  # a stolen actor certificate
    bridge = None
    try:
        follower = WeightFollower("sec", wire.RejectCounter())
        actor.subscribe(wire.key("sec", "weights"), lambda k, p: follower.take(p))
        time.sleep(1.0)
        learner.broadcast()
        assert _wait(lambda: follower.version == learner.version)  # the learner's weights arrive
        for payload in actor.query(wire.key("sec", "weights", "latest")):
            follower.take(payload, timed=False)
        # the evil peer's weights, of a later epoch, never reach the actor
        tensors = {k: np.zeros_like(v) for k, v in follower.tensors.items()}
        forged = wire.encode("weights", "evil", run="sec", epoch=2 ** 62, version=10 ** 6, sent_at=time.time(),
                             tensors=tensors)
        put = evil.publisher(wire.key("sec", "weights"))
        for _ in range(5):
            put(forged)
        time.sleep(1.0)
        assert follower.version == learner.version and follower.stamp[0] < 2 ** 62
        # a certified actor's transitions reach the replay
        before = learner.replay.inserted
        sender = TransitionSender(actor, "sec", "a0", wire.RejectCounter())
        sender.send(lambda stream, seq: _transitions(4, seq=seq, stream=stream, run="sec"))
        assert _wait(lambda: learner.ingest() >= 0 and learner.replay.inserted == before + 4), (learner.rejects.counts, learner.ledger.stored, learner.received)
        # the bridge takes the learner's agent, never the evil peer's, and no forged acks
        from bridge.learner_link import LearnerLink

        evil.serve(wire.key("sec", "agent", "latest"), lambda: b"forged agent")
        evil.publisher(wire.key("sec", "acks"))(wire.encode("acks", "evil", run="sec", stored={}, acked={},
                                                            streams={}))
        bridge = LearnerLink(None, RUN_CONFIG["task"], RUN_CONFIG["method"], zenoh_config=files["zenoh-bridge"],
                             wait=20)
        got = bridge.newest_agent(timeout=5.0)
        assert got["version"] == learner.version and bridge.rejects.total == 0
        evil.publisher(wire.key("sec", "acks"))(wire.encode("acks", "evil", run="sec", stored={}, acked={},
                                                            streams={}))
        time.sleep(1.0)
        assert bridge.transitions.spool.acks == 0 and bridge.rejects.total == 0
        learner.publish_acks()  # the learner's own acks do arrive
        assert _wait(lambda: bridge.transitions.spool.acks >= 1)
    finally:
        for t in (actor, evil):
            t.close()
        if bridge is not None:
            bridge.close()


def test_cbl_status_with_the_observers_certificate(secured):
    _, _, files, _ = secured
    rc, out, err = run_cli("status", "--zenoh-config", files["zenoh-observer"], "--json")
    assert rc == 0, err
    assert json.loads(out)["run"] == "sec" and json.loads(out)["learner_alive"]
    rc, out, err = run_cli("status", "--zenoh-config", files["zenoh-actor"], "--json", "--timeout", "1")
    assert rc != 0 or json.loads(out)["learner_version"] is None  # an actor may not ask for the status


# ----------------------------------------------------------------------------- one identity per process
def _alive(session_args, pattern="cbl/*/alive/**") -> list:
    s = open_session(**session_args)
    try:
        time.sleep(0.3)
        return sorted(str(r.ok.key_expr) for r in s.liveliness().get(pattern, timeout=2.0) if r.ok is not None)
    finally:
        s.close()


@pytest.fixture(scope="module")
def identities(tmp_path_factory):
    d = tmp_path_factory.mktemp("ids")
    endpoint = f"tls/localhost:{free_port()}"
    rc, out, err = run_cli("certs", "--out", str(d), "--listen", endpoint, "--actors", "3", "--bridges", "1", "--json")
    assert rc == 0, err
    files = json.loads(out)
    router = open_session(config_file=files["zenoh-router"])
    learner = Learner("ids", RUN_CONFIG, CFG, {"config_file": files["zenoh-learner"]}, broadcast_every=None)
    try:
        yield d, files, learner
    finally:
        learner.close()
        router.close()


def test_cbl_certs_issues_one_identity_per_actor_and_bridge(identities, tmp_path):
    d, files, _ = identities
    for i in range(3):
        assert (d / f"actor-{i}.pem").is_file() and (d / f"actor-{i}-key.pem").is_file()
        assert profile_identity(d / "zenoh" / f"actor-{i}.json5") == ("actor", f"actor{i}")
    assert profile_identity(files["zenoh-bridge-0"]) == ("bridge", "bridge0")
    assert not (d / "actor.pem").exists() and not (d / "bridge.pem").exists()  # no key that speaks for all
    for name in ("router", "learner", "observer"):  # their names stay
        assert Path(files[f"zenoh-{name}"]) == d / "zenoh" / f"{name}.json5"
    assert profile_identity(files["zenoh-learner"]) is None
    rc, _, err = run_main("certs", "--out", str(tmp_path / "x"), "--actors", "0")
    assert rc == 2 and "--actors" in err and len(err.strip().splitlines()) == 1


def test_an_actor_identity_speaks_only_for_itself(identities):
    d, files, learner = identities
    evil = ZenohTransport(config_file=files["zenoh-actor-1"])  # actor1's certificate, stolen
    try:
        evil.token(wire.key("ghost", "alive", "learner"))  # a run of its own making
        evil.token(wire.key("ids", "alive", "learner"))  # or the real run's learner place
        evil.token(wire.key("ids", "alive", "actor", "actor0"))  # another actor's token
        evil.token(wire.key("ids", "alive", "actor", "actor1r2"))  # its own restart's: allowed
        time.sleep(1.0)
        observer = {"config_file": files["zenoh-observer"]}
        tokens = _alive(observer)
        assert tokens == ["cbl/ids/alive/actor/actor1r2", "cbl/ids/alive/learner"], tokens
        st = query_status(observer, None)  # one run: the ghost's token never arrived
        assert st["run"] == "ids" and st["actors"] == ["actor1r2"]
        before, rejects = learner.replay.inserted, dict(learner.rejects.counts)
        # transitions under another actor's id, on its key: the router drops them
        evil.publisher(wire.key("ids", "transitions", "actor0"))(
            _transitions(4, run="ids", actor_id="actor0", stream=2 ** 62))  # a newer stream would hijack it
        # on its own key but claiming another's id: the learner refuses them
        evil.publisher(wire.key("ids", "transitions", "actor1"))(_transitions(4, run="ids", actor_id="actor0"))
        time.sleep(1.0)
        learner.ingest()
        assert learner.replay.inserted == before and "actor0" not in learner.ledger.streams
        assert learner.rejects.counts[("actor1", "transitions", "id is not its key's")] == \
            rejects.get(("actor1", "transitions", "id is not its key's"), 0) + 1
        # its own id works
        sender = TransitionSender(evil, "ids", "actor1", wire.RejectCounter())
        sender.send(lambda stream, seq: _transitions(4, seq=seq, stream=stream, run="ids", actor_id="actor1"))
        assert _wait(lambda: learner.ingest() >= 0 and learner.replay.inserted == before + 4)
    finally:
        evil.close()


def test_cbl_actors_takes_one_actor_per_profile_and_refuses_a_mismatch(identities):
    _, files, _ = identities
    a0, a1 = files["zenoh-actor-0"], files["zenoh-actor-1"]
    for argv, why in ((["--zenoh-config", a0, "--zenoh-config", a0], "same actor (actor0)"),
                      (["--zenoh-config", files["zenoh-bridge-0"]], "not an actor's"),
                      (["--zenoh-config", a0, "--zenoh-config", files["zenoh-learner"]], "no per-actor certificate"),
                      (["--zenoh-config", a0, "--zenoh-config", a1, "--num", "3"], "one actor runs per profile"),
                      (["--zenoh-config", a0, "--id-prefix", "x"], "--id-prefix does not apply")):
        rc, _, err = run_main("actors", *argv)
        assert rc == 2 and why in err and len(err.strip().splitlines()) == 1, (argv, err)


def test_a_bridge_identity_speaks_as_its_certificates_id(identities):
    from bridge.learner_link import LearnerLink

    _, files, learner = identities
    link = LearnerLink(None, RUN_CONFIG["task"], RUN_CONFIG["method"], zenoh_config=files["zenoh-bridge-0"], wait=20)
    try:
        assert link.bridge_id == "bridge0" and link.newest_agent(timeout=5.0)["version"] == learner.version
        before = learner.replay.inserted
        link.transitions.send(lambda stream, seq: _transitions(3, seq=seq, stream=stream, run="ids",
                                                               actor_id="bridge0"))
        assert _wait(lambda: learner.ingest() >= 0 and learner.replay.inserted == before + 3)
        with pytest.raises(CBLError, match="not a bridge's"):
            LearnerLink(None, RUN_CONFIG["task"], RUN_CONFIG["method"], zenoh_config=files["zenoh-actor-0"], wait=5)
    finally:
        link.close()


GRACE = 1.0  # s: the supervisor's link grace here (LINK_GRACE, 5 s, in a run)


def test_a_supervisor_is_not_fooled_by_a_spoofed_learner_token(tmp_path):
    """On an open network (no access control) anyone may declare the learner's token: the
    supervisor judges its actors only while the learner itself answers."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(mode="router", listen=[endpoint])  # where all meet, the learner gone or not
    learner = Learner("sp", RUN_CONFIG, CFG, {"connect": [endpoint]}, broadcast_every=None)
    sup = spoofer = None
    try:
        sup = ActorSupervisor({"connect": [endpoint]}, 1, run="sp", wait_for_learner=20, link_grace=GRACE)
        assert _wait(sup.judges_tokens, GRACE + 5)  # the learner answers: missing tokens count
        learner.close()
        learner = None
        assert _wait(lambda: not sup.judges_tokens(), 5)
        spoofer = open_session(connect=[endpoint])
        token = spoofer.liveliness().declare_token(wire.key("sp", "alive", "learner"))
        assert _wait(lambda: "cbl/sp/alive/learner" in _alive({"connect": [endpoint]}), 5)  # the spoof is there
        time.sleep(GRACE + 3)  # past the grace, and past two of the supervisor's polls
        assert not sup.judges_tokens() and not sup.learner_answers()
        token.undeclare()
    finally:
        for x in (sup, spoofer, learner, router):
            if x is not None:
                x.close()


@pytest.mark.chaos
def test_eight_actor_identities_train_through_the_secured_router_with_nothing_lost(tmp_path):
    d = tmp_path / "certs"
    endpoint = f"tls/localhost:{free_port()}"
    rc, out, err = run_cli("certs", "--out", str(d), "--listen", endpoint, "--actors", "8", "--json")
    assert rc == 0, err
    files = json.loads(out)
    run_dir = tmp_path / "run"
    router = TrainRun(run_dir / "router", ["router", "--zenoh-config", files["zenoh-router"], "--seconds", "600"],
                      log_name="router.log")
    learner = actors = None
    try:
        time.sleep(2.0)
        learner = TrainRun(run_dir / "learner", [
            "learner", "--task", "CBL-CubePushSimple-v0", "--method", "sac-gmm", "--run-dir", str(run_dir / "learner"),
            "--run", "eight", "--zenoh-config", files["zenoh-learner"], "--budget-episodes", "200",
            "--eval-episodes", "0", "--json"], log_name="learner.log")
        profiles = [a for i in range(8) for a in ("--zenoh-config", files[f"zenoh-actor-{i}"])]
        actors = TrainRun(run_dir / "actors", ["actors", *profiles, "--seed", "0", "--out", str(run_dir / "actors"),
                                               "--wait", "240", "--json"], log_name="actors.log")
        seen: dict = {}

        def all_eight_live() -> bool:  # cbl status with the observer's certificate, while it runs
            try:
                seen.update(query_status({"config_file": files["zenoh-observer"]}, "eight"))
            except CBLError:
                return False
            return seen["live_actors"] == 8 and bool(seen["transitions"])
        assert _wait(all_eight_live, 240), seen
        assert seen["learner_alive"] and seen["actors"] == [f"actor{i}" for i in range(8)]
        rc = learner.wait(540)
        rc_actors = actors.wait(120)
    finally:
        for p in (learner, actors, router):
            if p is not None:
                p.kill()
    assert rc == 0 and rc_actors == 0, (learner.tail(3), actors.tail(3))
    assert json.loads(actors.stdout) == {"run": "eight", "actors": 8, "restarts": 0}
    summary = json.loads((run_dir / "learner" / "summary.json").read_text())
    assert summary["actors_seen"] == 8 and summary["rejected_messages"] == 0, summary
    assert summary["updates"] > 0 and summary["actor_restarts"] == 0, summary  # it trained
    pids = json.loads((run_dir / "actors" / "actors.json").read_text())
    assert sorted(pids) == [f"actor{i}" for i in range(8)]
    audit = split_delivery_audit(run_dir)
    assert audit["actors_recorded"] == 8 and audit["lost"] == 0 and audit["duplicated"] == 0, audit
    assert audit["rows_sent"] == audit["replay_rows"] > 0, audit
