"""The replay buffer: a ring that wraps, and a state that round-trips (checkpoints)."""
import numpy as np

from learner.replay import ReplayBuffer


def test_replay_ring_wraps_and_round_trips():
    buf = ReplayBuffer(10, 2, 3)
    for i in range(25):
        buf.add(np.full(2, i), np.full(3, i), i, np.full(2, i + 1), 0.0)
    assert len(buf) == 10 and buf.inserted == 25
    assert set(buf.rewards.tolist()) == set(range(15, 25))
    b2 = ReplayBuffer(10, 2, 3)
    b2.load_state_dict(buf.state_dict())
    np.testing.assert_array_equal(b2.obs, buf.obs)
    assert b2.pos == buf.pos and b2.inserted == 25


def _filled(capacity: int, n: int) -> ReplayBuffer:
    buf = ReplayBuffer(capacity, 2, 3)
    for i in range(n):
        buf.add(np.full(2, i), np.full(3, i), i, np.full(2, i + 1), 0.0)
    return buf


def test_a_state_loads_into_another_capacity_keeping_the_newest_rows():
    for capacity, n in ((10, 25), (10, 7), (10, 10), (10, 20)):  # wrapped, partial, just full, pos at 0
        state = _filled(capacity, n).state_dict()
        smaller = ReplayBuffer(4, 2, 3)
        smaller.load_state_dict(state)
        assert len(smaller) == 4 and smaller.inserted == n
        assert smaller.rewards.tolist() == list(range(n - 4, n))  # the newest, oldest first
        np.testing.assert_array_equal(smaller.next_obs[:, 0], np.arange(n - 4, n) + 1)
        larger = ReplayBuffer(30, 2, 3)
        larger.load_state_dict(state)
        kept = min(n, capacity)
        assert len(larger) == kept and larger.rewards[:kept].tolist() == list(range(n - kept, n))
        larger.add(np.zeros(2), np.zeros(3), 99, np.zeros(2), 0.0)  # and it goes on after them
        assert larger.rewards[kept] == 99 and len(larger) == kept + 1
