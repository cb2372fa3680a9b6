"""The learner role's Zenoh side: transitions in, SAC updates, weights out. It knows no
simulator: what the actors need to build their episode (task, method, skill model, episode
and policy settings) arrives as a plain `run_config` dict and is served to them as is.

I/O (every key expression and message: docs/wire-protocol.md):
- it subscribes to `cbl/<run>/transitions/*`, `cbl/<run>/stats/actor/*`,
  `cbl/<run>/stats/supervisor/*` and `cbl/<run>/validation/*`. Callbacks only decode (bad
  messages are counted by `RejectCounter`, never raised) and queue or record; the learner's
  own loop moves the queue into the replay buffer;
- it broadcasts `weights` on `cbl/<run>/weights` every `broadcast_every` updates, with an
  increasing version, and answers the queryable `cbl/<run>/weights/latest` with the newest;
- it answers `cbl/<run>/run_config` (what a joining actor needs) and `cbl/<run>/status`
  (what `cbl status` prints);
- it holds the liveliness token `cbl/<run>/alive/learner`.

Rate limiter (the samples-per-insert idea of Reverb): an update samples `batch_size`
transitions, and the learner runs updates only while
updates * batch_size <= samples_per_insert * (inserted - learning_starts). Faster actors
therefore cannot starve it of work, and it never trains many times on data that is not
there. Until `learning_starts` transitions have arrived it only collects; counting inserts
from there (as `cbl train --local` does) avoids a burst of samples_per_insert x
learning_starts updates on the first few hundred transitions (in a measured run the skill
collapsed right after such a burst).

Policy lag is the learner's version minus the version that acted. It is recorded for
every incoming transition and reported as min / mean / max since the last report.

Policy selection, as in `cbl train --local`: a validating actor runs the deterministic
policy on the validation ICs and publishes a `validation` result for the weights version it
used; the learner keeps the weights of its last `SNAPSHOTS` broadcasts and stores the best
validated one as `best_actor`.
"""
from __future__ import annotations

import threading
import time
from collections import OrderedDict, deque

import numpy as np

from cbl_core import wire
from cbl_core.zenoh_session import open_session

from .replay import ReplayBuffer
from .sac import SAC, SACConfig

SNAPSHOTS = 64  # broadcast versions whose weights are kept for validation results


def policy_spec(obs_dim: int, act_dim: int, config: SACConfig) -> dict:
    """What an actor needs to build the policy network the learner trains."""
    return {"obs_dim": obs_dim, "act_dim": act_dim, "hidden": config.hidden, "input_scale": config.input_scale}


class Learner:
    def __init__(self, run: str, run_config: dict, sac_config: SACConfig, zenoh_args: dict, broadcast_every: int = 50,
                 samples_per_insert: float | None = None, seed: int = 0):
        import zenoh

        spec = run_config["policy_spec"]
        self.run, self.obs_dim, self.act_dim = run, int(spec["obs_dim"]), int(spec["act_dim"])
        self.run_config = run_config
        self.config = sac_config
        self.sac = SAC(self.obs_dim, self.act_dim, sac_config, seed=seed)
        self.replay = ReplayBuffer(sac_config.replay_capacity, self.obs_dim, self.act_dim, seed=seed)
        self.broadcast_every = broadcast_every
        self.samples_per_insert = (samples_per_insert if samples_per_insert is not None
                                   else sac_config.updates_per_transition * sac_config.batch_size)
        self.version = 0
        self.rejects = wire.RejectCounter()
        self._queue: deque = deque()
        self._lock = threading.Lock()
        self.actor_stats: dict = {}
        self.supervisor_restarts: dict = {}
        self.best = {"success": -1.0, "version": -1, "episodes": 0, "actor": None}
        self._snapshots: OrderedDict = OrderedDict()
        self._lags: list = []
        self.last_lag = {"min": None, "mean": None, "max": None}
        self.before = {"episodes": 0, "successes": 0}  # counts of the runs before a resume
        self._t0 = time.perf_counter()
        self.session = open_session(**zenoh_args)  # listen / connect / config_file
        s = self.session
        self._subs = [
            s.declare_subscriber(wire.key(run, "transitions", "*"), self._on_transitions),
            s.declare_subscriber(wire.key(run, "stats", "actor", "*"), self._on_actor_stats),
            s.declare_subscriber(wire.key(run, "stats", "supervisor", "*"), self._on_supervisor_stats),
            s.declare_subscriber(wire.key(run, "validation", "*"), self._on_validation)]
        self._weights_pub = s.declare_publisher(wire.key(run, "weights"),
                                                congestion_control=zenoh.CongestionControl.BLOCK)
        self._control_pub = s.declare_publisher(wire.key(run, "control"),
                                                congestion_control=zenoh.CongestionControl.BLOCK)
        self._run_config_msg = wire.encode("run_config", "learner", run=run, **run_config)
        self._latest_weights = self._encode_weights()
        self._queryables = [
            s.declare_queryable(wire.key(run, "weights", "latest"),
                                lambda q: q.reply(wire.key(run, "weights", "latest"), self._latest_weights)),
            s.declare_queryable(wire.key(run, "run_config"),
                                lambda q: q.reply(wire.key(run, "run_config"), self._run_config_msg)),
            s.declare_queryable(wire.key(run, "status"),
                                lambda q: q.reply(wire.key(run, "status"), self.status_message()))]
        self._token = s.liveliness().declare_token(wire.key(run, "alive", "learner"))

    # ------------------------------------------------------------------ callbacks (Zenoh threads)
    def _on_transitions(self, sample):
        sender = str(sample.key_expr).rsplit("/", 1)[-1]
        m = self.rejects.decode(sample.payload.to_bytes(), "transitions", sender,
                                dims={"obs": self.obs_dim, "actions": self.act_dim})
        if m is not None and self._ours(m, sender, "transitions"):
            with self._lock:
                self._queue.append(m)

    def _on_actor_stats(self, sample):
        sender = str(sample.key_expr).rsplit("/", 1)[-1]
        m = self.rejects.decode(sample.payload.to_bytes(), "actor_stats", sender)
        if m is not None and self._ours(m, sender, "actor_stats"):
            with self._lock:
                self.actor_stats[m["actor_id"]] = m.fields

    def _on_supervisor_stats(self, sample):
        sender = str(sample.key_expr).rsplit("/", 1)[-1]
        m = self.rejects.decode(sample.payload.to_bytes(), "supervisor_stats", sender)
        if m is not None and self._ours(m, sender, "supervisor_stats"):
            with self._lock:
                self.supervisor_restarts[m["supervisor_id"]] = m["restarts"]

    def _on_validation(self, sample):
        sender = str(sample.key_expr).rsplit("/", 1)[-1]
        m = self.rejects.decode(sample.payload.to_bytes(), "validation", sender)
        if m is None or not self._ours(m, sender, "validation") or m["episodes"] < 1:
            return
        success = m["successes"] / m["episodes"]
        with self._lock:
            snap = self._snapshots.get(m["weights_version"])
            if snap is not None and success > self.best["success"]:
                self.best = {"success": success, "version": m["weights_version"], "episodes": m["episodes"],
                             "actor": snap}

    def _ours(self, m, sender: str, kind: str) -> bool:
        if m["run"] != self.run:
            self.rejects.reject(sender, kind, "another run")
            return False
        return True

    # ------------------------------------------------------------------ the learner's loop
    def _encode_weights(self) -> bytes:
        tensors = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in self.sac.actor.state_dict().items()}
        with self._lock:
            self._snapshots[self.version] = tensors
            while len(self._snapshots) > SNAPSHOTS:
                self._snapshots.popitem(last=False)
        return wire.encode("weights", "learner", run=self.run, version=self.version, sent_at=time.time(),
                           tensors=tensors)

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
        start = max(c.learning_starts, c.batch_size)
        if self.replay.inserted < start:
            return 0
        budget = self.samples_per_insert * (self.replay.inserted - start) / c.batch_size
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

    def policy_lag(self) -> dict:
        """min / mean / max lag of the transitions since the last call (None if there were none)."""
        lags, self._lags = self._lags, []
        if lags:
            self.last_lag = {"min": float(min(lags)), "mean": float(np.mean(lags)), "max": float(max(lags))}
        else:
            self.last_lag = {"min": None, "mean": None, "max": None}
        return self.last_lag

    def actor_stats_copy(self) -> dict:
        """actor id -> the newest actor_stats fields it sent."""
        with self._lock:
            return {a: dict(f) for a, f in self.actor_stats.items()}

    def totals(self) -> dict:
        with self._lock:
            stats = list(self.actor_stats.values())
            restarts = sum(self.supervisor_restarts.values())
        keys = ("episodes", "successes", "collisions", "violations", "steps")
        tot = {k: sum(s[k] for s in stats) for k in keys}
        for k, v in self.before.items():
            tot[k] += v
        tot["actor_restarts"] = restarts
        return tot

    def status_message(self) -> bytes:
        tot = self.totals()
        return wire.encode("learner_status", "learner", run=self.run, version=self.version,
                           updates=self.sac.updates, transitions=self.replay.inserted,
                           replay_size=len(self.replay), episodes=tot["episodes"], successes=tot["successes"],
                           rejected_messages=self.rejects.total, actor_restarts=tot["actor_restarts"],
                           policy_lag=dict(self.last_lag), uptime_s=time.perf_counter() - self._t0)

    def send_control(self, command: str) -> None:
        self._control_pub.put(wire.encode("control", "learner", run=self.run, command=command))

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        for q in self._queryables:
            q.undeclare()
        self._token.undeclare()
        self.session.close()
