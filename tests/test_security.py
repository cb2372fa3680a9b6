"""The secured profile (docs/security.md): certificates made at test time by `cbl certs`, a
router with mutual TLS and access control (deploy/zenoh/secure/), and real Zenoh sessions
on loopback:
- a peer without the run's certificates gets no weights, and its transitions never reach
  the replay;
- a peer with an actor's certificate cannot publish weights, answer for the learner's
  agent or send acks (what the bridge takes as commands);
- correctly certified peers work: an actor's transitions reach the replay and it gets the
  weights; the bridge gets the learner's agent; `cbl status` sees the run."""
import json
import time

import numpy as np
import pytest

from actors.actor_process import WeightFollower
from cbl_core import wire
from cbl_core.delivery import TransitionSender
from cbl_core.errors import CBLError
from cbl_core.transport import ZenohTransport
from cbl_core.zenoh_session import free_port, open_session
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
