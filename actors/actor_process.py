"""The actor role: one ManiSkill environment, the policy on CPU, transitions out over a
`Transport` (cbl_core.transport: Zenoh in its own process, or the in-process bus of
`cbl train --local`).

An `Actor`, in named steps:
- it builds its episode from the learner's `run_config` (task, method, skill model,
  episode and policy settings), with the HAP constraint where the method has one;
- it asks the learner's queryable for the newest weights, then follows the broadcasts,
  swapping weights in only between batches, never mid-batch (`swap_in_newest`);
- `run_episode` samples the next IC of its seed stream, publishes its `Transition`s in
  small batches and, after the episode, its counts (`actor_stats`);
- every transitions message carries its sequence number and stays in the actor's spool
  until the learner's `acks` say it is stored and checkpointed; what the learner lacks
  is sent again, in order (cbl_core.delivery), so a learner crash or a cut link loses
  nothing the actor finished (up to the spool's bound) and stores nothing twice;
- a validating actor (one per supervisor) also runs, every `validation["every"]` of its
  episodes, the deterministic policy without observation noise on the validation ICs, and
  publishes the result for the weights version it used (the learner keeps the best);
- before each training episode it keeps pace with the learner (`keep_pace`): it waits
  while the learner's status says it owes more updates than its rate limiter's slack;
- it stops on a `control` message `stop`.

`actor_main` is the entry point of a spawned process (never forked: a child forked after
a Zenoh session opened would hang in zenoh.open). It runs on one thread for torch and
OpenMP, and also stops when its parent goes away.
"""
from __future__ import annotations

import json
import os
import threading
import time
from dataclasses import dataclass

import numpy as np

from cbl_core.delivery import SPOOL_MESSAGES, TransitionSender

# keep_pace: how often an actor asks a learner that is behind, how long one answer may
# take, and the longest it waits before one episode (a learner that stays behind that long
# is stuck, and the spool holds what the actor collects meanwhile).
PACE_POLL_S, PACE_QUERY_S, PACE_MAX_WAIT_S = 0.01, 0.5, 10.0


@dataclass
class Transition:
    """One refinement decision as the learner stores it (one row of a `transitions` message)."""
    obs: np.ndarray
    action: np.ndarray
    reward: float
    next_obs: np.ndarray
    done: float  # 1.0 where the episode terminated (SAC does not bootstrap past it)
    episode: int  # the actor's episode counter
    weights_version: int  # the weights that chose the action (-1: none had arrived)


def wait_for_learner(transport, run: str, rejects, stop=lambda: False) -> float:
    """The insert side of the learner's rate limiter: wait while the learner's `status`
    says it owes more updates than its `max_updates_owed`, at most PACE_MAX_WAIT_S, or
    until `stop()`. No answer (no learner) means go on. Returns the seconds waited."""
    from cbl_core import wire

    waiting_since = None
    while not stop():
        status = None
        for payload in transport.query(wire.key(run, "status"), timeout=PACE_QUERY_S):
            status = rejects.decode(payload, "learner_status", "learner", run=run) or status
        if status is None or status["updates_owed"] <= status["max_updates_owed"]:
            break
        now = time.perf_counter()
        waiting_since = now if waiting_since is None else waiting_since
        if now - waiting_since >= PACE_MAX_WAIT_S:
            break
        time.sleep(PACE_POLL_S)
    return 0.0 if waiting_since is None else time.perf_counter() - waiting_since


class WeightFollower:
    """Holds the newest weights received; the actor swaps them in between batches."""

    def __init__(self, run: str, rejects, shapes: dict | None = None):
        """`shapes`: name -> shape of the policy's state_dict; weights that differ are
        rejected here, so they never reach `load_state_dict` in the acting loop."""
        self.run, self.rejects, self.shapes = run, rejects, shapes
        self.lock = threading.Lock()
        self.version, self.tensors = -1, None
        self.stamp = (-1, -1)  # (learner epoch, version) of the weights held
        self.taken = 0  # weights taken so far: what `newer_than` compares
        self.received, self.latency_sum = 0, 0.0

    def take(self, payload: bytes, sender: str = "learner", timed: bool = True) -> None:
        """Keep `payload` if it is newer; `timed`: count its latency (broadcasts, not replies
        to the start-up query, whose weights may have been encoded long before)."""
        m = self.rejects.decode(payload, "weights", sender, run=self.run)
        if m is None:
            return
        if self.shapes is not None and {k: tuple(v.shape) for k, v in m["tensors"].items()} != self.shapes:
            self.rejects.reject(sender, "weights", "not this policy's tensors")
            return
        with self.lock:
            if (m["epoch"], m["version"]) > self.stamp:
                self.stamp, self.version, self.tensors = (m["epoch"], m["version"]), m["version"], m["tensors"]
                self.taken += 1
                if timed:  # publish-to-decode time; meaningful where both share a clock
                    self.received += 1
                    self.latency_sum += max(0.0, time.time() - m["sent_at"])

    def newer_than(self, taken: int):
        """(version, tensors, taken) of weights taken after the `taken`-th, else Nones."""
        with self.lock:
            return (self.version, self.tensors, self.taken) if self.taken > taken else (None, None, None)

    def mean_latency(self) -> float:
        with self.lock:
            return self.latency_sum / self.received if self.received else 0.0


class Actor:
    def __init__(self, run: str, actor_id: str, transport, seed: int, run_config: dict,
                 validate: bool = False, publish_every: int = 8, spool_messages: int = SPOOL_MESSAGES,
                 max_message_bytes: int | None = None):
        """`spool_messages`: the bound of its spool; `max_message_bytes`: the largest message
        it decodes (None: wire.MAX_MESSAGE_BYTES)."""
        import actors  # noqa: F401  (registers the tasks with ManiSkill)
        from cbl_core import wire
        from cbl_core.policy import TanhGaussianPolicy
        from cbl_core.skill_model import SkillModel

        from .methods import constraint_for, make_method_env
        from .skill_episode import EpisodeConfig

        self.run, self.actor_id, self.transport, self.seed = run, actor_id, transport, seed
        self.run_config, self.validate, self.publish_every = run_config, validate, publish_every
        self.rejects = wire.RejectCounter(max_bytes=max_message_bytes)
        spec = run_config["policy_spec"]
        self.policy = TanhGaussianPolicy(spec["obs_dim"], spec["act_dim"], spec["hidden"], spec["input_scale"])
        self.weights = WeightFollower(run, self.rejects, {k: tuple(v.shape) for k, v in self.policy.state_dict().items()})
        self.stop = threading.Event()
        t = transport
        t.token(wire.key(run, "alive", "actor", actor_id))
        t.subscribe(wire.key(run, "weights"), lambda k, p: self.weights.take(p))
        t.subscribe(wire.key(run, "control"), self._on_control)
        for payload in t.query(wire.key(run, "weights", "latest"), timeout=5.0):
            self.weights.take(payload, timed=False)
        self.transitions = TransitionSender(t, run, actor_id, self.rejects, spool_messages)
        self._put_stats = t.publisher(wire.key(run, "stats", "actor", actor_id), reliable=False)
        self._put_validation = t.publisher(wire.key(run, "validation", actor_id))

        task, method = run_config["task"], run_config["method"]
        cfg = EpisodeConfig.from_dict(run_config["episode_config"])
        self.env = make_method_env(task, method, SkillModel.from_dict(run_config["skill_model"]), cfg,
                                   constraint_for(task, method, cfg))
        self.acting_version, self.acting_taken = -1, 0
        self.episode = 0
        self.counts = dict.fromkeys(wire.EPISODE_COUNTS, 0)
        self._buffer: list = []
        self.sent = {"transitions": 0, "validations": 0}
        self.paced_s = 0.0  # s spent waiting for the learner (keep_pace)
        self._t0 = time.perf_counter()

    def _on_control(self, key: str, payload: bytes) -> None:
        m = self.rejects.decode(payload, "control", "learner", run=self.run)
        if m is not None and m["command"] == "stop":
            self.stop.set()

    # ------------------------------------------------------------------ steps
    def swap_in_newest(self) -> None:
        import torch

        version, tensors, taken = self.weights.newer_than(self.acting_taken)
        if version is not None:
            self.policy.load_state_dict({k: torch.as_tensor(np.array(v)) for k, v in tensors.items()})
            self.acting_version, self.acting_taken = version, taken

    def act(self, obs: np.ndarray) -> np.ndarray:
        self.swap_in_newest()  # between batches only
        if self.acting_version < 0:  # no weights yet: "change nothing"
            return np.zeros(self.env.action_space.shape, np.float32)
        return self.policy.act(obs)

    def _record(self, obs, action, reward, next_obs, done, info) -> None:
        self._buffer.append(Transition(obs, action, float(reward), next_obs, done, self.episode, self.acting_version))
        self.counts["steps"] += info.get("steps", 1)
        if len(self._buffer) >= self.publish_every:
            self.flush()

    def keep_pace(self) -> float:
        """Wait until the learner keeps up (`wait_for_learner`); the seconds waited."""
        waited = wait_for_learner(self.transport, self.run, self.rejects, self.stop.is_set)
        self.paced_s += waited
        return waited

    def run_episode(self) -> dict:
        """One training episode on the next IC, once the learner has kept up: transitions
        and counts published; a validation after it where one is due."""
        from .envs import train_ic_seed
        from .episode_rollout import count_episode, run_episode

        self.keep_pace()
        ep = run_episode(self.env, train_ic_seed(self.seed, self.episode), self.act, on_step=self._record,
                         stop=self.stop.is_set)
        self.flush()
        self.episode += 1
        outcome = {k: ep[k] for k in ("success", "collision", "violation")}
        count_episode(self.counts, ep)
        self.publish_stats()
        val = self.run_config["validation"]
        if (self.validate and int(val["every"]) > 0 and self.episode % int(val["every"]) == 0
                and self.acting_version >= 0 and not self.stop.is_set()):
            self.validate_policy(int(val["episodes"]))
        return outcome

    def flush(self) -> None:
        from cbl_core import wire

        self.transitions.redeliver()
        if not self._buffer:
            return
        b = self._buffer
        self.transitions.send(lambda stream, seq: wire.encode(
            "transitions", self.actor_id, run=self.run, actor_id=self.actor_id, stream=stream, seq=seq,
            episode_ids=np.array([t.episode for t in b], np.int64),
            weights_version=int(min(t.weights_version for t in b)),
            obs=np.array([t.obs for t in b], np.float32), actions=np.array([t.action for t in b], np.float32),
            rewards=np.array([t.reward for t in b], np.float32),
            next_obs=np.array([t.next_obs for t in b], np.float32), dones=np.array([t.done for t in b], np.float32)))
        self.sent["transitions"] += len(b)
        self._buffer = []

    def publish_stats(self) -> None:
        from cbl_core import wire

        self._put_stats(wire.encode(
            "actor_stats", self.actor_id, run=self.run, actor_id=self.actor_id,
            steps_per_s=self.counts["steps"] / max(1e-9, time.perf_counter() - self._t0), paced_s=self.paced_s,
            weights_version=self.acting_version, weights_received=self.weights.received,
            weights_latency_s=self.weights.mean_latency(), **self.counts))

    def validate_policy(self, episodes: int) -> int:
        """The newest weights, deterministic, without observation noise, on the validation
        ICs of the run's seed; the result goes to the learner. Returns the successes."""
        from cbl_core import wire

        from .envs import validation_ic_seed
        from .skill_episode import evaluation_config
        from .episode_rollout import run_episode

        self.swap_in_newest()
        # (plain SAC's env has no constraint to lift)
        train_cfg, train_constraint = self.env.config, getattr(self.env, "constraint", None)
        self.env.config = evaluation_config(train_cfg)
        if not train_cfg.constrain_evaluation and train_constraint is not None:
            self.env.constraint = None  # the paper's constraint acts in training only
        ok = 0
        try:
            for i in range(episodes):
                ok += run_episode(self.env, validation_ic_seed(int(self.run_config["seed"]), i),
                                  lambda o: self.policy.act(o, deterministic=True), stop=self.stop.is_set)["success"]
                if self.stop.is_set():  # the run ends: its spool's drain comes first, and a
                    return ok           # validation cut short is no result to report
        finally:
            self.env.config = train_cfg
            if train_constraint is not None:
                self.env.constraint = train_constraint
        self._put_validation(wire.encode("validation", self.actor_id, run=self.run, actor_id=self.actor_id,
                                         weights_version=self.acting_version, episodes=episodes, successes=ok))
        self.sent["validations"] += 1
        return ok

    def close(self) -> None:
        self.env.close()


def actor_main(run: str, actor_id: str, zenoh_args: dict, seed: int, run_config: dict,
               validate: bool = False, publish_every: int = 8, max_episodes: int | None = None,
               delivery_file: str | None = None, spool_messages: int = SPOOL_MESSAGES,
               max_message_bytes: int | None = None) -> None:
    """A spawned actor process over Zenoh, until `stop`, `max_episodes` or an orphaning.
    On `stop` it waits (a few seconds at most) until the learner has stored all it sent,
    and writes its delivery record (`TransitionSender.record`) to `delivery_file`."""
    os.environ["OMP_NUM_THREADS"] = "1"
    import torch

    from cbl_core.transport import ZenohTransport

    torch.set_num_threads(1)
    transport = ZenohTransport(**zenoh_args)
    actor = Actor(run, actor_id, transport, seed, run_config, validate, publish_every, spool_messages,
                  max_message_bytes)
    parent = os.getppid()
    try:
        while not actor.stop.is_set() and (max_episodes is None or actor.episode < max_episodes):
            if os.getppid() != parent:
                break  # the supervisor died: do not linger as an orphan
            actor.run_episode()
        if actor.stop.is_set():
            actor.flush()
            actor.transitions.drain()
            if delivery_file is not None:
                from cbl_core.atomic import atomic_write_text

                atomic_write_text(delivery_file, json.dumps({**actor.transitions.record(), "rows": actor.sent["transitions"]}))
    finally:
        actor.close()
        transport.close()
