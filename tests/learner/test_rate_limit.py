"""The learner's per-identity rate limit (learner/rate_limit.py): a flooding identity has
its excess counted and dropped before decoding, its restarts count as it, and the others
are untouched; an honest actor's dropped transitions come back from its spool."""
import pytest

from cbl_core import wire
from cbl_core.delivery import TransitionSender
from cbl_core.transport import InProcessTransport
from learner.learner import Learner
from learner.rate_limit import IdentityRateLimit
from small_learner import CFG, RUN_CONFIG, transitions_message


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_the_limit_is_a_rate_over_the_window_per_identity():
    clock = Clock()
    limit = IdentityRateLimit(10, window_s=2.0, clock=clock)
    assert sum(limit.admit("a") for _ in range(50)) == 20  # 10/s over 2 s
    assert all(limit.admit("b") for _ in range(20))  # another identity is not charged
    clock.t = 1.0
    assert not limit.admit("a")
    clock.t = 2.01  # the first 2 s have passed: room again
    assert sum(limit.admit("a") for _ in range(50)) == 20
    assert limit.dropped == 31 + 30
    assert all(IdentityRateLimit(None).admit("a") for _ in range(10_000))
    with pytest.raises(ValueError):
        IdentityRateLimit(0)


def test_a_flooding_identity_is_dropped_and_counted_and_the_others_lose_nothing():
    bus = InProcessTransport()
    learner = Learner("t1", RUN_CONFIG, CFG, bus, broadcast_every=None, max_messages_per_s=20)
    cap = 20 * 5  # 20 per second over the 5 s window
    flood = bus.publisher(wire.key("t1", "transitions", "a0"))
    for seq in range(3 * cap):  # faster than the limit: all within the window
        flood(transitions_message(2, seq=seq, actor_id="a0"))
    restarted = bus.publisher(wire.key("t1", "transitions", "a0r1"))  # a restart is the same identity
    restarted(transitions_message(2, seq=0, actor_id="a0r1"))
    honest = TransitionSender(bus, "t1", "a1", wire.RejectCounter())
    for _ in range(10):
        honest.send(lambda stream, seq: transitions_message(3, seq=seq, stream=stream, actor_id="a1"))
    learner.ingest()
    over = {k: n for k, n in learner.rejects.counts.items() if k[2] == "over its rate limit"}
    assert over == {("a0", "transitions", "over its rate limit"): 2 * cap, ("a0r1", "transitions",
                                                                           "over its rate limit"): 1}
    assert learner.ledger.stored["a1"] == 9 and learner.ledger.streams["a1"] == honest.stream
    assert learner.replay.inserted == cap * 2 + 10 * 3
    learner.close()


def test_an_honest_actor_over_the_limit_loses_nothing_its_spool_sends_it_again():
    bus, clock = InProcessTransport(), Clock()
    learner = Learner("t1", RUN_CONFIG, CFG, bus, broadcast_every=None, max_messages_per_s=1)
    learner.rate_limit.clock = clock
    sender = TransitionSender(bus, "t1", "a1", wire.RejectCounter())
    sender.resend_after = 0.0  # resend at once what the acks say is missing (the clock here is fake)
    for _ in range(12):  # 5 pass (1 per second over 5 s), 7 are dropped and stay spooled
        sender.send(lambda stream, seq: transitions_message(2, seq=seq, stream=stream, actor_id="a1"))
    learner.ingest()
    learner.publish_acks()
    assert learner.replay.inserted == 10 and learner.rate_limit.dropped == 7
    for step in range(1, 40):  # each second one more fits; redelivery resends the spool
        clock.t = 5.0 * step
        sender.redeliver()
        learner.ingest()
        learner.publish_acks()
    assert learner.replay.inserted == 24 and learner.ledger.stored["a1"] == 11
    learner.close()
