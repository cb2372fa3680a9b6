"""The actor role: one ManiSkill environment, the policy on CPU, transitions out over Zenoh.

`actor_main` is the entry point of a spawned process (never forked: a child forked after
a Zenoh session opened would hang in zenoh.open). It runs on one thread for torch and
OpenMP, and does the following:
- it declares the liveliness token `cbl/<run>/alive/actor/<id>`;
- it asks the learner's queryable for the newest weights, then follows the broadcasts,
  swapping weights in only between batches, never mid-batch;
- it samples ICs from its own seed stream and runs the method's episode, with the HAP
  constraint where the method has one;
- it publishes transitions in small batches with BLOCK congestion control, and its
  counts after every episode;
- it stops on a `control` message `stop`, or when its parent goes away.
"""
from __future__ import annotations

import os
import threading
import time

import numpy as np


def actor_main(run: str, actor_id: str, task: str, method: str, connect: list[str], seed: int,
               skill_model: dict, episode_config: dict, policy_spec: dict, publish_every: int = 8,
               max_episodes: int | None = None) -> None:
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
    session = open_session(connect=connect)
    token = session.liveliness().declare_token(wire.key(run, "alive", "actor", actor_id))
    rejects = wire.RejectCounter()
    latest = {"version": -1, "tensors": None}
    lock = threading.Lock()
    stop = threading.Event()

    def take_weights(payload: bytes, sender: str):
        m = rejects.decode(payload, "weights", sender)
        if m is not None and m["run"] == run:
            with lock:
                if m["version"] > latest["version"]:
                    latest.update(version=m["version"], tensors=m["tensors"])

    def on_control(sample):
        m = rejects.decode(sample.payload.to_bytes(), "control", "launcher")
        if m is not None and m["command"] == "stop":
            stop.set()

    session.declare_subscriber(wire.key(run, "weights"), lambda s: take_weights(s.payload.to_bytes(), "learner"))
    session.declare_subscriber(wire.key(run, "control"), on_control)
    for reply in session.get(wire.key(run, "weights", "latest"), timeout=5.0):
        if reply.ok is not None:
            take_weights(reply.ok.payload.to_bytes(), "learner")

    model = SkillModel.from_dict(skill_model)
    cfg = EpisodeConfig(**episode_config)
    env = make_method_env(task, method, model, cfg, constraint_for(task, method))
    policy = TanhGaussianPolicy(policy_spec["obs_dim"], policy_spec["act_dim"], policy_spec["hidden"],
                                policy_spec["input_scale"])
    acting_version = -1
    pub = session.declare_publisher(wire.key(run, "transitions", actor_id),
                                    congestion_control=zenoh.CongestionControl.BLOCK)
    stats_pub = session.declare_publisher(wire.key(run, "stats", "actor", actor_id))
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

    episode = 0
    while not stop.is_set() and (max_episodes is None or episode < max_episodes):
        if os.getppid() != parent:
            break  # the launcher died: do not linger as an orphan
        obs, _ = env.reset(seed=train_ic_seed(seed, episode))
        done, info = False, {}
        while not done and not stop.is_set():
            with lock:  # newest weights, swapped in between batches only
                if latest["version"] > acting_version:
                    policy.load_state_dict({k: torch.as_tensor(np.array(v)) for k, v in latest["tensors"].items()})
                    acting_version = latest["version"]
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
                                  weights_version=acting_version, **counts))
    env.close()
    token.undeclare()
    session.close()
