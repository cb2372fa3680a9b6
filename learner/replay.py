"""A numpy ring replay buffer of (obs, action, reward, next obs, done) transitions."""
from __future__ import annotations

import numpy as np


class ReplayBuffer:
    def __init__(self, capacity: int, obs_dim: int, act_dim: int, seed: int = 0):
        self.capacity = int(capacity)
        self.obs = np.zeros((self.capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((self.capacity, obs_dim), np.float32)
        self.actions = np.zeros((self.capacity, act_dim), np.float32)
        self.rewards = np.zeros(self.capacity, np.float32)
        self.dones = np.zeros(self.capacity, np.float32)
        self.pos = 0
        self.size = 0
        self.inserted = 0
        self.rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return self.size

    def add(self, obs, action, reward, next_obs, done) -> None:
        self.add_batch(np.asarray(obs)[None], np.asarray(action)[None], np.asarray([reward]),
                       np.asarray(next_obs)[None], np.asarray([done]))

    def add_batch(self, obs, actions, rewards, next_obs, dones) -> None:
        n = len(obs)
        idx = (self.pos + np.arange(n)) % self.capacity
        self.obs[idx], self.actions[idx], self.rewards[idx] = obs, actions, rewards
        self.next_obs[idx], self.dones[idx] = next_obs, dones
        self.pos = int((self.pos + n) % self.capacity)
        self.size = int(min(self.capacity, self.size + n))
        self.inserted += n

    def sample(self, batch_size: int) -> dict:
        idx = self.rng.integers(0, self.size, size=batch_size)
        return {"obs": self.obs[idx], "actions": self.actions[idx], "rewards": self.rewards[idx],
                "next_obs": self.next_obs[idx], "dones": self.dones[idx]}

    def state_dict(self) -> dict:
        n = self.size
        return {"obs": self.obs[:n].copy(), "actions": self.actions[:n].copy(), "rewards": self.rewards[:n].copy(),
                "next_obs": self.next_obs[:n].copy(), "dones": self.dones[:n].copy(),
                "pos": self.pos, "size": self.size, "inserted": self.inserted, "capacity": self.capacity}

    def load_state_dict(self, d: dict) -> None:
        """Restore a state_dict, also one saved at another capacity (a resume with a new
        `--replay-capacity`): then the rows go in oldest first, so the newest are kept."""
        n, pos = int(d["size"]), int(d["pos"])
        if int(d.get("capacity", self.capacity)) == self.capacity:
            for k in ("obs", "actions", "rewards", "next_obs", "dones"):
                getattr(self, k)[:n] = d[k]
            self.pos, self.size, self.inserted = pos, n, int(d["inserted"])
            return
        order = np.roll(np.arange(n), -pos) if n and pos < n else np.arange(n)  # a full ring's oldest is at pos
        keep = order[-self.capacity:]
        m = len(keep)
        for k in ("obs", "actions", "rewards", "next_obs", "dones"):
            getattr(self, k)[:m] = np.asarray(d[k])[keep]
        self.pos, self.size, self.inserted = m % self.capacity, m, int(d["inserted"])
