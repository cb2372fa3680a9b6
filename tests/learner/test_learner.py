"""The learner role over a real Zenoh session on loopback, without a simulator: its
queryables (newest weights for late joiners, run configuration, status), the rate
limiter, validation-based policy selection and counting of bad messages."""
import dataclasses
import time

import numpy as np
import pytest
import zenoh

from cbl_core import wire
from cbl_core.waiting import wait_until
from cbl_core.zenoh_session import open_session
from helpers import free_port
from small_learner import ACT, CFG, OBS, RUN_CONFIG, transitions_message as _transitions
from learner.learner import Learner
from learner.metrics import EpisodeWindow

@pytest.fixture
def pair():
    port = free_port()
    learner = Learner("t1", RUN_CONFIG, CFG, {"listen": [f"tcp/127.0.0.1:{port}"]}, broadcast_every=10)
    peer = open_session(connect=[f"tcp/127.0.0.1:{port}"])
    time.sleep(0.5)
    yield learner, peer
    peer.close()
    learner.close()


def _get(peer, *parts, kind):
    for r in peer.get(wire.key("t1", *parts), timeout=5.0):
        if r.ok is not None:
            return wire.decode(r.ok.payload.to_bytes(), kind)
    raise AssertionError(f"no reply on {parts}")


def test_late_joiner_gets_the_newest_weights_and_run_config(pair):
    learner, peer = pair
    for _ in range(3):
        learner.broadcast()
    m = _get(peer, "weights", "latest", kind="weights")
    assert m["version"] == 3 == learner.version
    for k, v in learner.sac.actor.state_dict().items():
        np.testing.assert_array_equal(m["tensors"][k], v.numpy())
    cfg = _get(peer, "run_config", kind="run_config")
    assert {k: cfg[k] for k in RUN_CONFIG} == RUN_CONFIG


def test_rate_limiter_status_and_lag(pair):
    learner, peer = pair
    pub = peer.declare_publisher(wire.key("t1", "transitions", "a0"), congestion_control=zenoh.CongestionControl.BLOCK)
    pub.put(_transitions(8))
    assert wait_until(lambda: learner.ingest() or learner.replay.inserted == 8, 10.0)
    assert learner.updates_allowed() == 0  # below learning_starts: collect only
    learner.version = 4
    pub.put(_transitions(24, version=1, seq=1))
    assert wait_until(lambda: learner.ingest() or learner.replay.inserted == 32, 10.0)
    # samples per insert = 2 updates per transition, counted from learning_starts (16):
    # (32 - 16) * 2 = 32 updates, never more.
    assert learner.updates_allowed() == 32
    while learner.step(max_updates=50):
        pass
    assert learner.sac.updates == 32 and learner.updates_allowed() == 0
    assert learner.version == 4 + 3  # a broadcast every 10 updates
    lag = learner.policy_lag()
    assert lag == {"min": 0.0, "mean": (8 * 0 + 24 * 3) / 32, "max": 3.0}
    st = _get(peer, "status", kind="learner_status")
    assert st["transitions"] == 32 and st["updates"] == 32 and st["version"] == 7
    assert st["policy_lag"]["max"] == 3.0 and st["rejected_messages"] == 0


def test_actors_wait_while_the_learner_owes_updates():
    """The insert side of the rate limiter: status reports the updates owed, and
    `wait_for_learner` holds an actor back until the learner has run them."""
    import threading

    from actors.actor_process import wait_for_learner
    from cbl_core.transport import ZenohTransport

    port = free_port()
    learner = Learner("t1", RUN_CONFIG, dataclasses.replace(CFG, max_updates_owed=8),
                      {"listen": [f"tcp/127.0.0.1:{port}"]})
    actor_link = ZenohTransport(connect=[f"tcp/127.0.0.1:{port}"])
    try:
        time.sleep(0.5)
        pub = actor_link.publisher(wire.key("t1", "transitions", "a0"))
        pub(_transitions(40))
        assert wait_until(lambda: learner.ingest() or learner.replay.inserted == 40, 10.0)
        st = wire.decode(actor_link.query(wire.key("t1", "status"))[0], "learner_status")
        assert st["updates_owed"] == (40 - 16) * 2 == 48 and st["max_updates_owed"] == 8
        # nobody steps the learner: the actor waits, then (stop) gives up
        stop_at = time.perf_counter() + 0.5
        waited = wait_for_learner(actor_link, "t1", wire.RejectCounter(), stop=lambda: time.perf_counter() > stop_at)
        assert 0.3 < waited < 2.0
        # the learner catches up 4 updates per 50 ms: the actor goes on once at most 8 are owed
        def catch_up():
            while learner.updates_allowed() > 0:
                learner.step(max_updates=4)
                time.sleep(0.05)
        threading.Thread(target=catch_up, daemon=True).start()
        waited = wait_for_learner(actor_link, "t1", wire.RejectCounter())
        assert learner.updates_allowed() <= 8 + 4 and waited > 0.3
        # a learner that keeps up costs nothing, and no learner at all means go on
        assert wait_until(lambda: learner.updates_allowed() == 0, 10.0)
        assert wait_for_learner(actor_link, "t1", wire.RejectCounter()) == 0.0
        assert wait_for_learner(actor_link, "another-run", wire.RejectCounter()) == 0.0
    finally:
        actor_link.close()
        learner.close()


def test_bad_messages_are_counted_and_never_stored(pair):
    learner, peer = pair
    pub = peer.declare_publisher(wire.key("t1", "transitions", "evil"), congestion_control=zenoh.CongestionControl.BLOCK)
    bad = [b"garbage", _transitions(4, obs=np.full((4, OBS), np.nan, np.float32)),
           _transitions(4, actions=np.zeros((4, ACT + 1), np.float32)), _transitions(4, run="other")]
    for b in bad:
        pub.put(b)
    assert wait_until(lambda: learner.rejects.total == len(bad), 10.0)
    learner.ingest()
    assert learner.replay.inserted == 0


def test_validation_keeps_the_best_broadcast_weights(pair):
    learner, peer = pair
    learner.broadcast()
    v_good = learner.version
    good = {k: v.numpy().copy() for k, v in learner.sac.actor.state_dict().items()}
    with np.errstate(all="ignore"):
        for p in learner.sac.actor.parameters():
            p.data += 1.0
    learner.broadcast()
    pub = peer.declare_publisher(wire.key("t1", "validation", "a0"), congestion_control=zenoh.CongestionControl.BLOCK)
    for version, ok in ((v_good, 12), (learner.version, 7), (999, 20)):  # 999: never broadcast
        pub.put(wire.encode("validation", "a0", run="t1", actor_id="a0", weights_version=version,
                            episodes=20, successes=ok))
    assert wait_until(lambda: learner.best["version"] == v_good, 10.0)
    time.sleep(0.3)
    assert learner.best["version"] == v_good and learner.best["success"] == 0.6
    for k, v in good.items():
        np.testing.assert_array_equal(learner.best["actor"][k], v)
    # a tie goes to the newer weights, however late its report comes; an older tie does not
    v_tie = learner.version
    learner.broadcast()
    for version in (learner.version, v_tie):
        pub.put(wire.encode("validation", "a0", run="t1", actor_id="a0", weights_version=version,
                            episodes=20, successes=12))
    assert wait_until(lambda: learner.best["version"] == learner.version, 10.0)
    time.sleep(0.3)
    assert learner.best["version"] == learner.version and learner.best["success"] == 0.6


def test_episode_window():
    w = EpisodeWindow(50)
    assert w.rates(20, {"s": 10, "c": 2}) == {"s": 0.5, "c": 0.1}  # fewer than 50 episodes: since the start
    assert w.rates(100, {"s": 50, "c": 2})["s"] == 0.5
    r = w.rates(130, {"s": 80, "c": 13})  # since the newest mark >= 50 back: (20, 10, 2)
    assert r["s"] == pytest.approx(70 / 110) and r["c"] == pytest.approx(11 / 110)
    assert w.rates(160, {"s": 90, "c": 13})["s"] == pytest.approx(40 / 60)  # now (100, 50)


def test_a_crash_mid_checkpoint_leaves_the_previous_one(tmp_path):
    """A learner killed while writing policy.pt: the previous checkpoint still loads."""
    import subprocess
    import sys

    from cbl_core.checkpoint import load_checkpoint, save_checkpoint

    path = tmp_path / "policy.pt"
    save_checkpoint(path, {"task": "t", "method": "m", "counters": {"updates": 1}})
    code = (
        "import os, signal, torch\n"
        "from cbl_core import checkpoint\n"
        "def dying_save(obj, f):\n"
        "    open(f, 'wb').write(b'half a checkpoint')\n"
        "    os.kill(os.getpid(), signal.SIGKILL)\n"
        "torch.save = dying_save\n"
        f"checkpoint.save_checkpoint({str(path)!r}, {{'task': 't', 'method': 'm', 'counters': {{'updates': 2}}}})\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=120)
    assert p.returncode == -9
    assert load_checkpoint(path)["counters"]["updates"] == 1
