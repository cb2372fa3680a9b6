"""The learner role: transitions in over Zenoh, SAC updates, weights out. It knows no
simulator.

I/O (key expressions in docs/wire-protocol.md):
- it subscribes to `cbl/<run>/transitions/*` and `cbl/<run>/stats/actor/*`. Callbacks
  only decode (bad messages are counted by `RejectCounter`, never raised) and queue; the
  learner's own loop moves the queue into the replay buffer;
- it broadcasts `weights` on `cbl/<run>/weights` every `broadcast_every` updates, with an
  increasing version, and answers the queryable `cbl/<run>/weights/latest` with the newest;
- it holds the liveliness token `cbl/<run>/alive/learner`.

Rate limiter (the samples-per-insert idea of Reverb): an update samples `batch_size`
transitions, and the learner runs updates only while
updates * batch_size <= samples_per_insert * inserted. Faster actors therefore cannot
starve it of work, and it never trains many times on data that is not there. Until
`learning_starts` transitions have arrived it only collects.

Policy lag is the learner's version minus the version that acted. It is recorded for
every incoming transition and reported as min / mean / max since the last report.
"""
from __future__ import annotations

import threading
from collections import deque

import numpy as np

from cbl_core import wire
from cbl_core.zenoh_session import open_session

from .replay import ReplayBuffer
from .sac import SAC, SACConfig


class Learner:
    def __init__(self, run: str, obs_dim: int, act_dim: int, sac_config: SACConfig, listen: list[str],
                 broadcast_every: int = 50, samples_per_insert: float | None = None, seed: int = 0):
        import zenoh

        self.run, self.obs_dim, self.act_dim = run, obs_dim, act_dim
        self.config = sac_config
        self.sac = SAC(obs_dim, act_dim, sac_config, seed=seed)
        self.replay = ReplayBuffer(sac_config.replay_capacity, obs_dim, act_dim, seed=seed)
        self.broadcast_every = broadcast_every
        self.samples_per_insert = (samples_per_insert if samples_per_insert is not None
                                   else sac_config.updates_per_transition * sac_config.batch_size)
        self.version = 0
        self.rejects = wire.RejectCounter()
        self._queue: deque = deque()
        self._lock = threading.Lock()
        self.actor_stats: dict = {}
        self._lags: list = []
        self.session = open_session(listen=listen)
        self._subs = [
            self.session.declare_subscriber(wire.key(run, "transitions", "*"), self._on_transitions),
            self.session.declare_subscriber(wire.key(run, "stats", "actor", "*"), self._on_stats)]
        self._weights_pub = self.session.declare_publisher(
            wire.key(run, "weights"), congestion_control=zenoh.CongestionControl.BLOCK)
        self._queryable = self.session.declare_queryable(wire.key(run, "weights", "latest"), self._on_query)
        self._token = self.session.liveliness().declare_token(wire.key(run, "alive", "learner"))
        self._latest_weights = self._encode_weights()

    # ------------------------------------------------------------------ callbacks (Zenoh threads)
    def _on_transitions(self, sample):
        sender = str(sample.key_expr).rsplit("/", 1)[-1]
        m = self.rejects.decode(sample.payload.to_bytes(), "transitions", sender,
                                dims={"obs": self.obs_dim, "actions": self.act_dim})
        if m is not None and m["run"] == self.run:
            with self._lock:
                self._queue.append(m)

    def _on_stats(self, sample):
        sender = str(sample.key_expr).rsplit("/", 1)[-1]
        m = self.rejects.decode(sample.payload.to_bytes(), "actor_stats", sender)
        if m is not None and m["run"] == self.run:
            with self._lock:
                self.actor_stats[m["actor_id"]] = m.fields

    def _on_query(self, query):
        query.reply(wire.key(self.run, "weights", "latest"), self._latest_weights)

    # ------------------------------------------------------------------ the learner's loop
    def _encode_weights(self) -> bytes:
        tensors = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in self.sac.actor.state_dict().items()}
        return wire.encode("weights", "learner", run=self.run, version=self.version, tensors=tensors)

    def broadcast(self) -> None:
        self.version += 1
        self._latest_weights = self._encode_weights()
        self._weights_pub.put(self._latest_weights)

    def ingest(self) -> int:
        with self._lock:
            batch = list(self._queue)
            self._queue.clear()
        n = 0
        for m in batch:
            self.replay.add_batch(m["obs"], m["actions"], m["rewards"], m["next_obs"], m["dones"])
            self._lags.extend([self.version - m["weights_version"]] * len(m["rewards"]))
            n += len(m["rewards"])
        return n

    def updates_allowed(self) -> int:
        c = self.config
        if self.replay.inserted < max(c.learning_starts, c.batch_size):
            return 0
        budget = self.samples_per_insert * self.replay.inserted / c.batch_size
        return max(0, int(budget) - self.sac.updates)

    def step(self, max_updates: int = 8) -> int:
        """Ingest, then run up to `max_updates` updates the rate limiter allows; broadcast."""
        self.ingest()
        n = min(max_updates, self.updates_allowed())
        for _ in range(n):
            self.sac.update(self.replay.sample(self.config.batch_size))
            if self.sac.updates % self.broadcast_every == 0:
                self.broadcast()
        return n

    def policy_lag(self, reset: bool = True) -> dict:
        lags, self._lags = self._lags, ([] if reset else self._lags)
        if not lags:
            return {"min": float("nan"), "mean": float("nan"), "max": float("nan")}
        return {"min": float(min(lags)), "mean": float(np.mean(lags)), "max": float(max(lags))}

    def totals(self) -> dict:
        with self._lock:
            stats = list(self.actor_stats.values())
        keys = ("episodes", "successes", "collisions", "violations", "steps")
        return {k: sum(s[k] for s in stats) for k in keys}

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._queryable.undeclare()
        self._token.undeclare()
        self.session.close()



def policy_spec(sac: SAC) -> dict:
    return {"obs_dim": sac.obs_dim, "act_dim": sac.act_dim, "hidden": sac.config.hidden,
            "input_scale": sac.config.input_scale}

