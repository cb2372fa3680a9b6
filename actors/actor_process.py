"""The actor role: one ManiSkill environment, the policy on CPU, transitions out over Zenoh.

`actor_main` is the entry point of a spawned process (never forked: a child forked after
a Zenoh session opened would hang in zenoh.open). It runs on one thread for torch and
OpenMP, and does the following:
- it declares the liveliness token `cbl/<run>/alive/actor/<id>`;
- it builds its episode from the learner's `run_config` (task, method, skill model,
  episode and policy settings), with the HAP constraint where the method has one;
- it asks the learner's queryable for the newest weights, then follows the broadcasts,
  swapping weights in only between batches, never mid-batch;
- it samples ICs from its own seed stream and publishes transitions in small batches with
  BLOCK congestion control, and its counts after every episode;
- a validating actor (one per supervisor) also runs, every `validation["every"]` of its
  episodes, the deterministic policy without observation noise on the validation ICs, and
  publishes the result for the weights version it used (the learner keeps the best);
- it stops on a `control` message `stop`, or when its parent goes away.
"""
from __future__ import annotations

import os
import threading
import time

import numpy as np


class WeightFollower:
    """Holds the newest weights received; the actor swaps them in between batches."""

    def __init__(self, run: str, rejects):
        self.run, self.rejects = run, rejects
        self.lock = threading.Lock()
        self.version, self.tensors = -1, None
        self.received, self.latency_sum = 0, 0.0

    def take(self, payload: bytes, sender: str = "learner", timed: bool = True) -> None:
        """Keep `payload` if it is newer; `timed`: count its latency (broadcasts, not replies
        to the start-up query, whose weights may have been encoded long before)."""
        from cbl_core import wire

        m = self.rejects.decode(payload, "weights", sender)
        if m is None or m["run"] != self.run:
            return
        with self.lock:
            if m["version"] > self.version:
                self.version, self.tensors = m["version"], m["tensors"]
                if timed:  # publish-to-decode time; meaningful where both share a clock
                    self.received += 1
                    self.latency_sum += max(0.0, time.time() - m["sent_at"])

    def newer_than(self, version: int):
        with self.lock:
            return (self.version, self.tensors) if self.version > version else (None, None)

    def mean_latency(self) -> float:
        with self.lock:
            return self.latency_sum / self.received if self.received else 0.0


def _validate(env, policy, seed_stream, episodes: int) -> int:
    """Deterministic policy, no observation noise, on the validation ICs: successes."""
    from dataclasses import replace

    from .envs import validation_ic_seed
    from .episode_rollout import run_episode

    train_cfg = env.config
    env.config = replace(train_cfg, obs_noise_std=0.0)
    try:
        return sum(run_episode(env, validation_ic_seed(seed_stream, i), lambda o: policy.act(o, deterministic=True))
                   ["success"] for i in range(episodes))
    finally:
        env.config = train_cfg


def actor_main(run: str, actor_id: str, zenoh_args: dict, seed: int, run_config: dict,
               validate: bool = False, publish_every: int = 8, max_episodes: int | None = None) -> None:
    os.environ["OMP_NUM_THREADS"] = "1"
    import torch
    import zenoh

    import actors  # noqa: F401  (registers the tasks with ManiSkill)
    from cbl_core import wire
    from cbl_core.policy import TanhGaussianPolicy
    from cbl_core.skill_model import SkillModel
    from cbl_core.zenoh_session import open_session

    from .envs import train_ic_seed
    from .methods import constraint_for, make_method_env
    from .skill_episode import EpisodeConfig

    torch.set_num_threads(1)
    session = open_session(**zenoh_args)
    token = session.liveliness().declare_token(wire.key(run, "alive", "actor", actor_id))
    rejects = wire.RejectCounter()
    weights = WeightFollower(run, rejects)
    stop = threading.Event()

    def on_control(sample):
        m = rejects.decode(sample.payload.to_bytes(), "control", "learner")
        if m is not None and m["run"] == run and m["command"] == "stop":
            stop.set()

    session.declare_subscriber(wire.key(run, "weights"), lambda s: weights.take(s.payload.to_bytes()))
    session.declare_subscriber(wire.key(run, "control"), on_control)
    for reply in session.get(wire.key(run, "weights", "latest"), timeout=5.0):
        if reply.ok is not None:
            weights.take(reply.ok.payload.to_bytes(), timed=False)

    task, method = run_config["task"], run_config["method"]
    model = SkillModel.from_dict(run_config["skill_model"])
    env = make_method_env(task, method, model, EpisodeConfig(**run_config["episode_config"]),
                          constraint_for(task, method))
    spec = run_config["policy_spec"]
    policy = TanhGaussianPolicy(spec["obs_dim"], spec["act_dim"], spec["hidden"], spec["input_scale"])
    val_every, val_episodes = int(run_config["validation"]["every"]), int(run_config["validation"]["episodes"])
    acting_version = -1
    pub = session.declare_publisher(wire.key(run, "transitions", actor_id),
                                    congestion_control=zenoh.CongestionControl.BLOCK)
    stats_pub = session.declare_publisher(wire.key(run, "stats", "actor", actor_id))
    val_pub = session.declare_publisher(wire.key(run, "validation", actor_id),
                                        congestion_control=zenoh.CongestionControl.BLOCK)
    buf: list = []
    counts = {"episodes": 0, "successes": 0, "collisions": 0, "violations": 0, "steps": 0}
    t0 = time.perf_counter()
    parent = os.getppid()

    def flush():
        if not buf:
            return
        cols = list(zip(*buf))
        pub.put(wire.encode(
            "transitions", actor_id, run=run, actor_id=actor_id,
            episode_ids=np.asarray(cols[5], np.int64), weights_version=int(min(cols[6])),
            obs=np.asarray(cols[0], np.float32), actions=np.asarray(cols[1], np.float32),
            rewards=np.asarray(cols[2], np.float32), next_obs=np.asarray(cols[3], np.float32),
            dones=np.asarray(cols[4], np.float32)))
        buf.clear()

    def swap_in_newest():
        nonlocal acting_version
        version, tensors = weights.newer_than(acting_version)
        if version is not None:
            policy.load_state_dict({k: torch.as_tensor(np.array(v)) for k, v in tensors.items()})
            acting_version = version

    episode = 0
    while not stop.is_set() and (max_episodes is None or episode < max_episodes):
        if os.getppid() != parent:
            break  # the supervisor died: do not linger as an orphan
        obs, _ = env.reset(seed=train_ic_seed(seed, episode))
        done, info = False, {}
        while not done and not stop.is_set():
            swap_in_newest()  # between batches only
            act = policy.act(obs) if acting_version >= 0 else np.zeros(env.action_space.shape, np.float32)
            nxt, r, term, trunc, info = env.step(act)
            buf.append((obs, act, r, nxt, float(term), episode, acting_version))
            counts["steps"] += info.get("steps", 1)
            obs, done = nxt, term or trunc
            if len(buf) >= publish_every:
                flush()
        flush()
        episode += 1
        counts["episodes"] += 1
        counts["successes"] += int(bool(info.get("success")))
        counts["collisions"] += int(bool(info.get("collision")))
        counts["violations"] += int(bool(info.get("violation")))
        stats_pub.put(wire.encode("actor_stats", actor_id, run=run, actor_id=actor_id,
                                  steps_per_s=counts["steps"] / max(1e-9, time.perf_counter() - t0),
                                  weights_version=acting_version, weights_received=weights.received,
                                  weights_latency_s=weights.mean_latency(), **counts))
        if validate and val_every > 0 and episode % val_every == 0 and acting_version >= 0 and not stop.is_set():
            swap_in_newest()
            ok = _validate(env, policy, int(run_config["seed"]), val_episodes)
            val_pub.put(wire.encode("validation", actor_id, run=run, actor_id=actor_id,
                                    weights_version=acting_version, episodes=val_episodes, successes=ok))
    env.close()
    token.undeclare()
    session.close()
