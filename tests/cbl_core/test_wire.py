"""The wire protocol: round trips, and every kind of bad message rejected and counted,
also when it arrives through a real Zenoh session on loopback."""
import logging
import time

import msgpack
import numpy as np
import pytest

from cbl_core import wire
from cbl_core.wire import RejectCounter, WireError, decode, encode, key
from helpers import REPO, free_port

B, OBS, ACT = 4, 6, 35


def transitions(**over):
    f = dict(run="r1", actor_id="a0", stream=1, seq=0, episode_ids=np.arange(B, dtype=np.int64), weights_version=3,
             obs=np.random.rand(B, OBS).astype(np.float32), actions=np.random.rand(B, ACT).astype(np.float32),
             rewards=np.random.rand(B).astype(np.float32), next_obs=np.random.rand(B, OBS).astype(np.float32),
             dones=np.zeros(B, np.float32))
    f.update(over)
    return f


def test_round_trips():
    f = transitions()
    m = decode(encode("transitions", "a0", **f), "transitions", dims={"obs": OBS, "actions": ACT})
    assert m.kind == "transitions" and m.sender == "a0" and m["weights_version"] == 3
    for k in ("obs", "actions", "rewards", "next_obs", "dones", "episode_ids"):
        np.testing.assert_array_equal(m[k], f[k])
        assert m[k].dtype == f[k].dtype
    w = {"actor.mean.weight": np.random.rand(35, 256).astype(np.float32), "step": np.array([7])}
    m = decode(encode("weights", "learner", run="r1", epoch=1, version=12, sent_at=time.time(), tensors=w), "weights")
    assert m["version"] == 12 and set(m["tensors"]) == set(w)
    np.testing.assert_array_equal(m["tensors"]["actor.mean.weight"], w["actor.mean.weight"])
    stats = dict(run="r1", actor_id="a0", episodes=5, successes=2, collisions=1, arm_collisions=1, violations=0, branch_switches=2,
                 steps=600, steps_per_s=812.5, paced_s=1.5, weights_version=3, weights_received=4, weights_latency_s=0.002)
    assert decode(encode("actor_stats", "a0", **stats)).fields == stats
    assert decode(encode("control", "launcher", run="r1", command="stop"))["command"] == "stop"
    status = dict(run="r1", version=3, updates=150, updates_owed=4, max_updates_owed=64, transitions=90, replay_size=90, episodes=30, successes=12,
                  rejected_messages=0, duplicates=2, out_of_order=1, actor_restarts=1, policy_lag={"min": 0.0, "mean": 0.5, "max": 1.0},
                  uptime_s=12.5)
    assert decode(encode("learner_status", "learner", **status), "learner_status").fields == status
    val = dict(run="r1", actor_id="a0", weights_version=3, episodes=20, successes=11)
    assert decode(encode("validation", "a0", **val), "validation").fields == val
    agent = dict(run="r1", version=4, updates=200, sac_config={"lr": 3e-4},
                 tensors={"critic.net.0.weight": np.ones((2, 41, 8), np.float32), "log_alpha": np.zeros(1, np.float32)})
    m = decode(encode("agent", "learner", **agent), "agent")
    assert m["updates"] == 200 and m["tensors"]["critic.net.0.weight"].shape == (2, 41, 8)
    with pytest.raises(WireError, match="negative agent version"):
        decode(encode("agent", "learner", **dict(agent, version=-1)), "agent")


def test_key_expressions():
    assert key("run7", "transitions", "a0") == "cbl/run7/transitions/a0"
    assert key("*", "alive", "**") == "cbl/*/alive/**"  # every run's tokens
    for bad in ("a/b", "**", "r*", "", "x y"):
        with pytest.raises(ValueError):
            key(bad, "weights")


def _raw(**over):
    d = msgpack.unpackb(encode("transitions", "a0", **transitions()), raw=False)
    d.update(over)
    return msgpack.packb(d, use_bin_type=True)


@pytest.mark.parametrize("payload, reason", [
    (b"\xc1\xff garbage", "undecodable"),
    (msgpack.packb([1, 2, 3]), "not a map"),
    (_raw(v=1), "protocol version"),  # the version before seq and acks
    (_raw(kind="nonsense"), "unknown kind"),
    (_raw(sender=""), "no sender"),
    (_raw(weights_version="3"), "weights_version"),
    (_raw(weights_version=True), "weights_version"),
])
def test_malformed_headers_are_rejected(payload, reason):
    with pytest.raises(WireError, match=reason):
        decode(payload, "transitions")


@pytest.mark.parametrize("over, reason", [
    (dict(obs=np.full((B, OBS), np.nan, np.float32)), "NaN"),
    (dict(rewards=np.array([1, np.inf, 0, 0], np.float32)), "NaN or infinite"),
    (dict(actions=np.random.rand(B + 1, ACT).astype(np.float32)), "batch"),
    (dict(obs=np.random.rand(B, OBS + 1).astype(np.float32),
          next_obs=np.random.rand(B, OBS + 1).astype(np.float32)), "width"),
    (dict(next_obs=np.random.rand(B, 3).astype(np.float32)), "width"),
    (dict(obs=np.random.rand(B, OBS).astype(np.complex64)), "dtype"),
])
def test_bad_arrays_are_rejected(over, reason):
    with pytest.raises(WireError, match=reason):
        decode(encode("transitions", "a0", **transitions(**over)), "transitions", dims={"obs": OBS, "actions": ACT})


def test_lying_shapes_and_missing_fields():
    d = msgpack.unpackb(encode("transitions", "a0", **transitions()), raw=False)
    d["obs"]["shape"] = [B, OBS + 2]  # bytes no longer match
    with pytest.raises(WireError, match="bytes"):
        decode(msgpack.packb(d, use_bin_type=True))
    d = msgpack.unpackb(encode("transitions", "a0", **transitions()), raw=False)
    del d["rewards"]
    with pytest.raises(WireError, match="missing field rewards"):
        decode(msgpack.packb(d, use_bin_type=True))
    with pytest.raises(WireError, match="expected"):
        decode(encode("control", "x", run="r", command="stop"), "transitions")
    with pytest.raises(WireError, match="control command"):
        decode(encode("control", "x", run="r", command="self-destruct"))


def test_counter_counts_every_reject_and_logs_once_per_sender_and_kind(caplog):
    c = RejectCounter()
    with caplog.at_level(logging.WARNING, logger="cbl.wire"):
        for i in range(500):
            assert c.decode(b"junk%d" % i, "transitions", "a0") is None
        for i in range(500):
            bad = encode("transitions", "a1", **transitions(obs=np.full((B, OBS), np.nan, np.float32)))
            assert c.decode(bad, "transitions", "a1") is None
    assert c.total == 1000
    assert len([r for r in caplog.records if r.name == "cbl.wire"]) == 2
    assert c.decode(encode("transitions", "a0", **transitions()), "transitions", "a0") is not None



def test_each_receiver_sets_its_own_message_size_limit():
    big = encode("transitions", "a0", **transitions())
    assert 1024 < len(big) < wire.MAX_MESSAGE_BYTES
    small = RejectCounter(max_bytes=1024)
    assert small.decode(big, "transitions", "a0") is None
    assert small.counts[("a0", "transitions", "over 1024 bytes")] == 1
    assert RejectCounter().decode(big, "transitions", "a0") is not None  # the default takes it
    with pytest.raises(ValueError, match="at least 1024"):
        RejectCounter(max_bytes=10)


def test_through_zenoh_on_loopback():
    """1,000 malformed messages and a few good ones over a real Zenoh link: only the good
    ones come out, the rest are counted, and the subscriber's callback never raises."""
    import zenoh

    port = free_port()

    def session(**eps):
        c = zenoh.Config()
        c.insert_json5("mode", '"peer"')
        c.insert_json5("scouting/multicast/enabled", "false")
        for k, v in eps.items():
            c.insert_json5(f"{k}/endpoints", f'["tcp/127.0.0.1:{v}"]')
        return zenoh.open(c)

    learner, actor = session(listen=port), session(connect=port)
    counter, good = RejectCounter(), []

    def on_sample(sample):
        sender = str(sample.key_expr).rsplit("/", 1)[-1]
        m = counter.decode(sample.payload.to_bytes(), "transitions", sender, dims={"obs": OBS, "actions": ACT})
        if m is not None:
            good.append(m)

    sub = learner.declare_subscriber(key("z", "transitions", "*"), on_sample)
    pub = actor.declare_publisher(key("z", "transitions", "a0"), congestion_control=zenoh.CongestionControl.BLOCK)
    time.sleep(0.5)
    for i in range(1000):
        pub.put(b"\x00garbage" + bytes([i % 256]))
        if i % 250 == 0:
            pub.put(encode("transitions", "a0", **transitions()))
    deadline = time.time() + 10
    while counter.total + len(good) < 1004 and time.time() < deadline:
        time.sleep(0.05)
    sub.undeclare()
    actor.close()
    learner.close()
    assert len(good) == 4 and counter.total == 1000
    assert all(m["obs"].shape == (B, OBS) for m in good)
    assert wire.PROTOCOL_VERSION == 2


def test_the_protocol_document_lists_what_the_code_accepts():
    """docs/wire-protocol.md and wire.SCHEMAS name the same kinds, each section names every
    field of its kind, and a field table names no field the code does not know."""
    import re
    doc = (REPO / "docs" / "wire-protocol.md").read_text()
    kinds_row = next(line for line in doc.splitlines() if line.startswith("| `kind` |"))
    assert set(re.findall(r"`(\w+)`", kinds_row.split("|")[3])) == set(wire.SCHEMAS)
    sections = dict(re.findall(r"^### `(\w+)`[^\n]*\n(.*?)(?=^##|\Z)", doc, re.S | re.M))
    assert set(sections) == set(wire.SCHEMAS)
    for kind, text in sections.items():
        named = set(re.findall(r"`(\w+)`", text))
        assert set(wire.SCHEMAS[kind]) <= named, (kind, set(wire.SCHEMAS[kind]) - named)
        table = {n for row in re.findall(r"^\| (`[^|]+)\|", text, re.M) for n in re.findall(r"`(\w+)`", row)}
        assert table <= set(wire.SCHEMAS[kind]), (kind, table - set(wire.SCHEMAS[kind]))
    assert set(re.findall(r"`(\w+)`", sections["control"])) & {"stop"} == wire.CONTROL_COMMANDS
