"""Delivery of transitions (cbl_core.delivery): the actor's spool and the learner's ledger
alone, then a real learner over real Zenoh on loopback that crashes and resumes from its
checkpoint while an actor's messages are in flight: nothing lost, nothing stored twice."""
import time

import numpy as np
import pytest

from cbl_core import wire
from cbl_core.waiting import wait_until
from cbl_core.delivery import Ledger, Spool, TransitionSender
from cbl_core.transport import ZenohTransport
from helpers import free_port
from cbl_core.checkpoint import load_checkpoint, save_checkpoint
from learner.learner import Learner
from learner.training_loop import checkpoint_payload, restore
from small_learner import ACT, CFG, OBS, RUN_CONFIG


def test_the_spool_keeps_what_is_not_acked_within_its_bound():
    s = Spool(limit=4)
    for i in range(6):
        s.add(b"m%d" % i, now=float(i))
    assert len(s) == 4 and s.dropped == 2 and s.next_seq == 6  # 0 and 1 were pushed out
    s.on_ack(acked=3, stored=5, now=6.0)
    assert len(s) == 2  # 4 and 5 wait for their checkpoint
    with pytest.raises(ValueError):
        Spool(limit=0)


def test_the_spool_sends_again_in_order_only_what_should_have_arrived():
    s = Spool()
    for i in range(5):
        s.add(b"m%d" % i, now=10.0 + i)
    s.on_ack(acked=-1, stored=1, now=11.5)  # message 2 was sent at 12, after this ack
    assert s.due(now=12.0, resend_after=3.0) == []
    s.on_ack(acked=-1, stored=1, now=15.5)  # 3.5 s after message 2 went: lost
    assert s.due(now=16.0, resend_after=3.0) == [b"m2", b"m3", b"m4"]
    assert s.due(now=16.1, resend_after=3.0) == []  # once per ack
    s.on_ack(acked=-1, stored=1, now=17.0)  # they were sent again at 16
    assert s.due(now=17.0, resend_after=3.0) == [] and s.resent == 3


def test_the_ledger_stores_each_message_once_and_in_order():
    led = Ledger()
    assert [led.admit("a", 5, q) for q in (0, 1, 1, 3, 2, 0)] == [True, True, False, False, True, False]
    assert led.stored == {"a": 2} and led.duplicates == 2 and led.out_of_order == 1
    assert led.acks() == ({}, {"a": 2}, {"a": 5})
    snap = led.snapshot()
    assert led.admit("a", 5, 3)
    led.checkpointed(snap)
    assert led.acks() == ({"a": 2}, {"a": 3}, {"a": 5})
    # an older process under the same id is stale; a newer one starts again from 0
    assert not led.admit("a", 4, 4) and led.duplicates == 3
    assert led.admit("a", 6, 0) and led.acks() == ({}, {"a": 0}, {"a": 6})
    led.restore({"stored": {"a": 1, "b": 7}, "streams": {"a": 5, "b": 2}})
    assert led.stored == led.acked == {"a": 1, "b": 7} and led.admit("a", 5, 2) and not led.admit("b", 2, 7)


def test_acks_are_validated():
    ok = wire.encode("acks", "learner", run="r", stored={"a0": 3}, acked={"a0": -1}, streams={"a0": 9})
    assert wire.decode(ok, "acks")["stored"] == {"a0": 3}
    for bad in ({"a0": -2}, {"a0": 1.5}, {"a0": True}, {"": 1}, {str(i): 0 for i in range(wire.MAX_ACK_ENTRIES + 1)}):
        with pytest.raises(wire.WireError):
            wire.decode(wire.encode("acks", "learner", run="r", stored=bad, acked={}, streams={}), "acks")
    t = dict(run="r", actor_id="a0", stream=1, seq=-1, episode_ids=np.zeros(1, np.int64), weights_version=0,
             obs=np.zeros((1, OBS), np.float32), actions=np.zeros((1, ACT), np.float32),
             rewards=np.zeros(1, np.float32), next_obs=np.zeros((1, OBS), np.float32), dones=np.zeros(1, np.float32))
    with pytest.raises(wire.WireError, match="negative seq"):
        wire.decode(wire.encode("transitions", "a0", **t), "transitions")


def test_a_learner_crash_loses_nothing_the_actor_finished_and_stores_nothing_twice(tmp_path):
    port = free_port()
    endpoint = {"listen": [f"tcp/127.0.0.1:{port}"]}
    a = Learner("t1", RUN_CONFIG, CFG, endpoint)
    actor = ZenohTransport(connect=[f"tcp/127.0.0.1:{port}"])
    sender = TransitionSender(actor, "t1", "a0", wire.RejectCounter(), resend_after=60.0)
    rows = []  # the reward of every row the actor finished, in order: each row is unique

    def send():
        r = np.random.rand(2).astype(np.float32)
        rows.extend(r.tolist())
        sender.send(lambda stream, seq: wire.encode(
            "transitions", "a0", run="t1", actor_id="a0", stream=stream, seq=seq, episode_ids=np.zeros(2, np.int64),
            weights_version=0, obs=np.random.rand(2, OBS).astype(np.float32),
            actions=np.random.rand(2, ACT).astype(np.float32), rewards=r,
            next_obs=np.random.rand(2, OBS).astype(np.float32), dones=np.zeros(2, np.float32)))

    def ingested(learner, n):
        return wait_until(lambda: learner.ingest() >= 0 and learner.replay.inserted == n, 10.0)

    def linked(learner):  # an ack has reached the actor: the link is up
        before = sender.spool.acks
        return wait_until(lambda: learner.publish_acks() or sender.spool.acks > before, 10.0)

    try:
        assert linked(a)
        for _ in range(6):
            send()
        assert ingested(a, 12)
        payload = checkpoint_payload(a, 0.0)
        save_checkpoint(tmp_path / "policy.pt", payload)
        a.ledger.checkpointed(payload["deliveries"])
        for _ in range(4):
            send()
        assert ingested(a, 20)
        a.publish_acks()
        assert wait_until(lambda: len(sender.spool) == 4, 10.0)  # 0-5 checkpointed; 6-9 only stored
    finally:
        a.close()  # the crash: 6-9 are gone with it
    for _ in range(2):
        send()  # no learner: these go nowhere
    b = Learner("t1", RUN_CONFIG, CFG, endpoint)
    try:
        restore(b, load_checkpoint(tmp_path / "policy.pt"))
        assert linked(b)  # the actor's session has found the new learner
        send()  # seq 12, past what b has: out of order
        assert wait_until(lambda: b.ingest() >= 0 and b.ledger.out_of_order == 1, 10.0)
        sender.resend_after = 0.3
        time.sleep(0.4)
        b.publish_acks()  # b has 0-5: the spool sends 6-12 again
        assert wait_until(lambda: sender.redeliver() >= 0 and b.ingest() >= 0 and b.replay.inserted == 2 * 13, 10.0)
        send()
        assert ingested(b, 2 * 14)
        assert b.ledger.stored == {"a0": 13} and b.ledger.duplicates == 0 and sender.spool.dropped == 0
        stored = b.replay.state_dict()["rewards"][:b.replay.inserted].reshape(-1)
        np.testing.assert_array_equal(stored, np.asarray(rows, np.float32))  # each once, in order
    finally:
        b.close()
        actor.close()
