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
