"""The learner role: transitions in, SAC updates, weights out, over any `Transport`
(cbl_core.transport: Zenoh between hosts, or the in-process bus of `cbl train --local`).
It knows no simulator: what the actors need to build their episode (task, method, skill
model, episode and policy settings) arrives as a plain `run_config` dict and is served to
them as is. The run loop around it (budgets, metrics, checkpoints) is
`learner/training_loop.py`.

I/O (every key expression and message: docs/wire-protocol.md):
- it subscribes to `cbl/<run>/transitions/*`, `cbl/<run>/stats/actor/*`,
  `cbl/<run>/stats/supervisor/*` and `cbl/<run>/validation/*`, each through `_subscribe`:
  callbacks only decode (bad messages are counted by `RejectCounter`, never raised) and
  queue or record; `ingest` moves the queue into the replay buffer. A message whose
  actor id is not its key's is refused (under the secured profile the router binds each
  key to one certificate, docs/security.md), and each sender identity's message rate is
  limited before decoding (learner/rate_limit.py);
- it broadcasts `weights` on `cbl/<run>/weights`, with an increasing version, and answers
  `cbl/<run>/weights/latest` with the newest, and `cbl/<run>/agent/latest` with the whole
  agent of that version (actor, critics, temperature: the bridge refines from it);
- it answers `cbl/<run>/run_config` (what a joining actor needs) and `cbl/<run>/status`
  (what `cbl status` prints);
- it holds the liveliness token `cbl/<run>/alive/learner`;
- it stores a transitions message only if its `seq` is the next of its actor, and
  broadcasts `acks` on `cbl/<run>/acks` (cbl_core.delivery: what is stored, and what is
  also checkpointed, per actor); the actors' spools send again what did not arrive.

Rate limiter (the samples-per-insert idea of Reverb): an update samples `batch_size`
transitions, and the learner runs updates only while
updates * batch_size <= samples_per_insert * (inserted - learning_starts). Faster actors
therefore cannot starve it of work, and it never trains many times on data that is not
there. Counting inserts from `learning_starts` avoids a burst of samples_per_insert x
learning_starts updates on the first few hundred transitions (in a measured run the skill
collapsed right after such a burst). The insert side has a slack too: `cbl/<run>/status`
reports the updates owed (allowed and not yet run), and an actor waits before its next
episode while they exceed `SACConfig.max_updates_owed` (actors/actor_process.py), so slow
updates hold the actors back instead of letting them collect on ever staler weights.

Policy lag is the learner's version minus the version that acted, recorded for every
incoming transition and reported as min / mean / max since the last report.

Policy selection: a validating actor runs the deterministic policy on the validation ICs
and publishes a `validation` result for the weights version it used; the learner keeps
the weights of its last `SNAPSHOTS` broadcasts and stores the best validated one.
"""
from __future__ import annotations

import threading
import time
from collections import OrderedDict, deque

import numpy as np

from cbl_core import wire
from cbl_core.delivery import Ledger
from cbl_core.identity import identity_of
from cbl_core.transport import as_transport

from .rate_limit import IdentityRateLimit
from .replay import ReplayBuffer
from .sac import SAC, SACConfig

SNAPSHOTS = 64  # broadcast versions whose weights are kept for validation results


def policy_spec(obs_dim: int, act_dim: int, config: SACConfig) -> dict:
    """What an actor needs to build the policy network the learner trains."""
    return {"obs_dim": obs_dim, "act_dim": act_dim, "hidden": config.hidden, "input_scale": config.input_scale}


class Learner:
    def __init__(self, run: str, run_config: dict, sac_config: SACConfig, transport,
                 broadcast_every: int | None = wire.BROADCAST_EVERY, samples_per_insert: float | None = None,
                 seed: int = 0, max_message_bytes: int | None = None, max_messages_per_s: float | None = None):
        """`transport`: a cbl_core.transport.Transport, or `open_session` arguments for Zenoh.
        The replay holds `sac_config.replay_capacity` transitions; `max_message_bytes` is
        the largest message it decodes (None: wire.MAX_MESSAGE_BYTES); `max_messages_per_s`:
        what one sender identity may send it (None: no limit; learner/rate_limit.py); `broadcast_every`:
        updates between weight broadcasts (None: only when `broadcast()` is called)."""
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
        # A restarted learner resumes the version of its checkpoint, below what its
        # predecessor may have broadcast since: the epoch tells followers its weights are newer.
        self.epoch = time.time_ns() // 1_000_000
        self.rejects = wire.RejectCounter(max_bytes=max_message_bytes)
        self.rate_limit = IdentityRateLimit(max_messages_per_s)
        self._queue: deque = deque()
        self._lock = threading.Lock()
        self.ledger = Ledger()  # touched on the learner's thread only (ingest, checkpoints, acks)
        self.actor_stats: dict = {}
        self.supervisor_restarts: dict = {}
        self.best = {"success": -1.0, "version": -1, "episodes": 0, "at_episode": 0, "actor": None}
        self.last_validation = None  # (weights version, success) of the newest validation result
        self.received = {"transitions": 0, "validations": 0}  # good messages' rows, as they arrive
        self._snapshots: OrderedDict = OrderedDict()
        self._lags: list = []
        self.last_lag = {"min": None, "mean": None, "max": None}
        self.before = dict.fromkeys(wire.EPISODE_COUNTS, 0)  # runs before a resume
        self._t0 = time.perf_counter()
        self.first_transitions_s = None  # s from opening its session to the first transitions message
        self.transport = t = as_transport(transport)
        self._subscribe("transitions", ("transitions", "*"), self._on_transitions,
                        dims={"obs": self.obs_dim, "actions": self.act_dim})
        self._subscribe("actor_stats", ("stats", "actor", "*"), self._on_actor_stats)
        self._subscribe("supervisor_stats", ("stats", "supervisor", "*"), self._on_supervisor_stats)
        self._subscribe("validation", ("validation", "*"), self._on_validation)
        self._put_weights = t.publisher(wire.key(run, "weights"))
        self._put_control = t.publisher(wire.key(run, "control"))
        self._put_acks = t.publisher(wire.key(run, "acks"))
        self._run_config_msg = wire.encode("run_config", "learner", run=run, **run_config)
        self._latest_weights, self._latest_agent = self._encode_weights(), self._encode_agent()
        t.serve(wire.key(run, "weights", "latest"), lambda: self._latest_weights)
        t.serve(wire.key(run, "agent", "latest"), lambda: self._latest_agent)
        t.serve(wire.key(run, "run_config"), lambda: self._run_config_msg)
        t.serve(wire.key(run, "status"), self.status_message)
        t.token(wire.key(run, "alive", "learner"))

    # ------------------------------------------------------------------ incoming messages
    def _subscribe(self, kind: str, parts: tuple, handle, dims: dict | None = None) -> None:
        """Decode every message on `cbl/<run>/<parts>`: a bad one, or one of another run, is
        counted and dropped; a good one goes to `handle(message)` (on the transport's thread)."""
        def on_sample(key: str, payload: bytes):
            sender = key.rsplit("/", 1)[-1]
            if not self.rate_limit.admit(identity_of(sender)):  # before decoding: a flood costs little
                self.rejects.reject(sender, kind, "over its rate limit")
                return
            m = self.rejects.decode(payload, kind, sender, dims=dims, run=self.run)
            if m is None:
                return
            if m.fields.get("actor_id", m.fields.get("supervisor_id", sender)) != sender:
                self.rejects.reject(sender, kind, "id is not its key's")  # none may speak for another
                return
            handle(m)
        self.transport.subscribe(wire.key(self.run, *parts), on_sample)

    @property
    def latest_weights(self) -> bytes:
        """The newest `weights` message, encoded (what `cbl/<run>/weights/latest` serves)."""
        return self._latest_weights

    @property
    def latest_agent(self) -> bytes:
        """The newest `agent` message, encoded (what `cbl/<run>/agent/latest` serves)."""
        return self._latest_agent

    def _on_transitions(self, m):
        with self._lock:
            if self.first_transitions_s is None:  # how long the actors took to reach this learner
                self.first_transitions_s = round(time.perf_counter() - self._t0, 2)
            self._queue.append(m)
            self.received["transitions"] += len(m["rewards"])

    def _on_actor_stats(self, m):
        with self._lock:
            old = self.actor_stats.get(m["actor_id"])
            if old is not None and m["episodes"] < old["episodes"]:
                # a new process under this id (a resumed run's actors): keep what the last one ran
                for k in self.before:
                    self.before[k] += int(old[k])
            self.actor_stats[m["actor_id"]] = m.fields

    def _on_supervisor_stats(self, m):
        with self._lock:
            self.supervisor_restarts[m["supervisor_id"]] = m["restarts"]

    def _on_validation(self, m):
        if m["episodes"] < 1:
            self.rejects.reject(m["actor_id"], "validation", "no episodes")
            return
        success = m["successes"] / m["episodes"]
        episodes = self.totals()["episodes"]
        with self._lock:
            self.received["validations"] += 1
            self.last_validation = (m["weights_version"], success)
            snap = self._snapshots.get(m["weights_version"])
            # A tie goes to the newer weights: once validation sits at its ceiling, the
            # earliest snapshot to reach it has the least training behind it (the drawer's
            # seed 1 kept its episode-500 weights, 90% on held-out ICs, final ones 100%).
            better = success > self.best["success"] or (
                success == self.best["success"] and m["weights_version"] > self.best["version"])
            if snap is not None and better:
                self.best = {"success": success, "version": m["weights_version"], "episodes": m["episodes"],
                             "at_episode": episodes, "actor": snap}

    # ------------------------------------------------------------------ the learner's work
    def _encode_weights(self) -> bytes:
        tensors = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in self.sac.actor.state_dict().items()}
        with self._lock:
            self._snapshots[self.version] = tensors
            while len(self._snapshots) > SNAPSHOTS:
                self._snapshots.popitem(last=False)
        return wire.encode("weights", "learner", run=self.run, epoch=self.epoch, version=self.version, sent_at=time.time(),
                           tensors=tensors)

    def _encode_agent(self) -> bytes:
        # Encoded here, on the learner's own thread, never inside an update: the queryable's
        # thread only hands out these bytes.
        return wire.encode("agent", "learner", run=self.run, version=self.version, updates=self.sac.updates,
                           sac_config=self.config.to_dict(), tensors=self.sac.networks())

    def broadcast(self) -> None:
        self.version += 1
        self._latest_weights, self._latest_agent = self._encode_weights(), self._encode_agent()
        self._put_weights(self._latest_weights)

    def ingest(self) -> int:
        with self._lock:
            batch = list(self._queue)
            self._queue.clear()
        n = 0
        for m in batch:
            if not self.ledger.admit(m["actor_id"], m["stream"], m["seq"]):
                continue  # a duplicate, or one past a lost message (its actor sends again)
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

    def step(self, max_updates: int | None = 8) -> int:
        """Ingest, then run the updates the rate limiter allows (at most `max_updates`;
        None: all of them), broadcasting every `broadcast_every` updates."""
        self.ingest()
        n = self.updates_allowed()
        n = n if max_updates is None else min(max_updates, n)
        for _ in range(n):
            self.sac.update(self.replay.sample(self.config.batch_size))
            if self.broadcast_every is not None and self.sac.updates % self.broadcast_every == 0:
                self.broadcast()
        return n

    # ------------------------------------------------------------------ what it reports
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

    def restore_counts(self, actor_stats: dict, before: dict) -> None:
        """A resumed run's counts: each actor's as checkpointed, and those of runs before."""
        with self._lock:
            self.actor_stats = dict(actor_stats)
            self.before = dict(before)

    def totals(self) -> dict:
        with self._lock:
            stats = list(self.actor_stats.values())
            restarts = sum(self.supervisor_restarts.values())
            before = dict(self.before)
        tot = {k: sum(s.get(k, 0) for s in stats) for k in wire.EPISODE_COUNTS}
        for k, v in before.items():
            tot[k] = tot.get(k, 0) + v
        tot["actor_restarts"] = restarts
        return tot

    def status_message(self) -> bytes:
        tot = self.totals()
        return wire.encode("learner_status", "learner", run=self.run, version=self.version,
                           updates=self.sac.updates, updates_owed=self.updates_allowed(),
                           max_updates_owed=int(self.config.max_updates_owed), transitions=self.replay.inserted,
                           replay_size=len(self.replay), episodes=tot["episodes"], successes=tot["successes"],
                           rejected_messages=self.rejects.total, duplicates=self.ledger.duplicates,
                           out_of_order=self.ledger.out_of_order, actor_restarts=tot["actor_restarts"],
                           policy_lag=dict(self.last_lag), uptime_s=time.perf_counter() - self._t0)

    def publish_acks(self) -> None:
        acked, stored, streams = self.ledger.acks()
        self._put_acks(wire.encode("acks", "learner", run=self.run, stored=stored, acked=acked, streams=streams))

    def send_control(self, command: str) -> None:
        self._put_control(wire.encode("control", "learner", run=self.run, command=command))

    def close(self) -> None:
        self.transport.close()
