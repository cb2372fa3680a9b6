"""`cbl bench pipeline`: the distributed system's costs, measured in one run.

1. Actor overhead: control steps/s of one actor process (policy inference, Zenoh
   publishing, weight following) against the same episode environment stepped bare (zero
   Δθ, nothing sent) in a process of its own. Target: at least 0.95x.
2. Scaling: control steps/s and transitions/s with 1 and with 2 actor processes.
3. Learner: SAC updates/s at batch 256 on a filled replay buffer.
4. Weight broadcast latency: publish-to-decode time of broadcasts to 2 actors (the actors
   report the mean over the broadcasts they received).
5. Peak memory (VmHWM) of each actor process and of this process, which hosts the learner.

Rates are taken in steady state: between two readings of the actors' running counts
`seconds` apart, after every actor has finished an episode. While actors run, the learner
here only ingests (no SAC updates), so the figures are the pipeline's own, not the
learner's competition for the same cores.
"""
from __future__ import annotations

import multiprocessing as mp
import resource
import time

import numpy as np


def _peak_mib(pid: int | None = None) -> float:
    if pid is None:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _bare_entry(run_config: dict, seconds: float, out) -> None:
    """The actor's environment stepped with zero Δθ, nothing published: steps/s."""
    import os

    os.environ["OMP_NUM_THREADS"] = "1"
    import torch

    import actors  # noqa: F401
    from actors.methods import constraint_for, make_method_env
    from actors.skill_episode import EpisodeConfig
    from cbl_core.skill_model import SkillModel

    torch.set_num_threads(1)
    task, method = run_config["task"], run_config["method"]
    env = make_method_env(task, method, SkillModel.from_dict(run_config["skill_model"]),
                          EpisodeConfig(**run_config["episode_config"]), constraint_for(task, method))
    zero = np.zeros(env.action_space.shape, np.float32)
    steps, t_start, episode = 0, None, 0
    while t_start is None or time.perf_counter() - t_start < seconds:
        env.reset(seed=1000 + episode)
        done = False
        while not done:
            _, _, term, trunc, info = env.step(zero)
            done = term or trunc
            if t_start is not None:
                steps += info.get("steps", 1)
        episode += 1
        if t_start is None:
            t_start = time.perf_counter()  # the first episode warms up
    out.put(steps / (time.perf_counter() - t_start))
    env.close()


def _run_actors(learner, run: str, zenoh_args: dict, run_config: dict, n: int, seconds: float,
                broadcast_every_s: float | None = None) -> dict:
    from actors.supervisor import _actor_entry

    ctx = mp.get_context("spawn")
    ids = [f"bench{n}a{i}" for i in range(n)]
    procs = [ctx.Process(target=_actor_entry, daemon=True, args=(run, aid, zenoh_args, 7 + i, run_config, False))
             for i, aid in enumerate(ids)]
    for p in procs:
        p.start()

    def reading():
        learner.ingest()
        with learner._lock:
            return {a: dict(learner.actor_stats[a]) for a in ids if a in learner.actor_stats}

    deadline = time.monotonic() + 180
    while len(reading()) < n:  # every actor has finished an episode
        if time.monotonic() > deadline:
            raise RuntimeError("actors did not start within 180 s")
        time.sleep(0.05)
    first, t1, inserted1 = reading(), time.perf_counter(), learner.replay.inserted
    last_broadcast = 0.0
    while time.perf_counter() - t1 < seconds:
        learner.ingest()
        if broadcast_every_s and time.perf_counter() - last_broadcast >= broadcast_every_s:
            last_broadcast = time.perf_counter()
            learner.broadcast()
        time.sleep(0.005)
    last, t2 = reading(), time.perf_counter()
    mem = [_peak_mib(p.pid) for p in procs]
    learner.send_control("stop")
    for p in procs:
        p.join(timeout=20)
        if p.is_alive():
            p.kill()
    dt = t2 - t1
    return {"steps_per_s": sum(last[a]["steps"] - first[a]["steps"] for a in ids) / dt,
            "transitions_per_s": (learner.replay.inserted - inserted1) / dt,
            "latency_s": [last[a]["weights_latency_s"] for a in ids],
            "broadcasts_received": [last[a]["weights_received"] for a in ids], "peak_mib": mem}


def _updates_per_s(obs_dim: int, act_dim: int, batch: int = 256, updates: int = 200) -> float:
    from learner.replay import ReplayBuffer
    from learner.sac import SAC, SACConfig

    cfg = SACConfig(batch_size=batch)
    sac = SAC(obs_dim, act_dim, cfg, seed=0)
    rb = ReplayBuffer(20_000, obs_dim, act_dim, seed=0)
    rng = np.random.default_rng(0)
    n = 10_000
    rb.add_batch(rng.normal(size=(n, obs_dim)).astype(np.float32), rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
                 rng.normal(size=n).astype(np.float32), rng.normal(size=(n, obs_dim)).astype(np.float32),
                 np.zeros(n, np.float32))
    for _ in range(20):
        sac.update(rb.sample(batch))
    t = time.perf_counter()
    for _ in range(updates):
        sac.update(rb.sample(batch))
    return updates / (time.perf_counter() - t)


def bench_pipeline(task: str, method: str, seconds: float = 15.0, progress: bool = True) -> dict:
    import torch

    from cbl_core.zenoh_session import free_local_endpoint
    from learner.learner_process import Learner

    from .launcher import make_run_config

    say = print if progress else (lambda *a, **k: None)
    run_config, sac_cfg = make_run_config(task, method, 0, progress)
    torch.set_num_threads(1)
    ctx = mp.get_context("spawn")
    say(f"[1/4] bare environment, {seconds:.0f} s ...")
    q = ctx.Queue()
    p = ctx.Process(target=_bare_entry, args=(run_config, seconds, q))
    p.start()
    bare = q.get(timeout=seconds + 240)
    p.join()
    endpoint = free_local_endpoint()
    run = "bench"
    learner = Learner(run, run_config, sac_cfg, {"listen": [endpoint]})
    learner.broadcast()
    try:
        say(f"[2/4] 1 actor with policy and publishing, {seconds:.0f} s ...")
        one = _run_actors(learner, run, {"connect": [endpoint]}, run_config, 1, seconds)
        say(f"[3/4] 2 actors, weights broadcast every 0.5 s, {seconds:.0f} s ...")
        two = _run_actors(learner, run, {"connect": [endpoint]}, run_config, 2, seconds, broadcast_every_s=0.5)
    finally:
        learner.close()
    say("[4/4] learner updates at batch 256 ...")
    spec = run_config["policy_spec"]
    ups = _updates_per_s(spec["obs_dim"], spec["act_dim"])
    return {"task": task, "method": method, "seconds": seconds, "bare_steps_per_s": bare,
            "actor_steps_per_s": one["steps_per_s"], "actor_overhead_ratio": one["steps_per_s"] / bare,
            "one_actor": {"steps_per_s": one["steps_per_s"], "transitions_per_s": one["transitions_per_s"]},
            "two_actors": {"steps_per_s": two["steps_per_s"], "transitions_per_s": two["transitions_per_s"]},
            "scaling_2_over_1": two["steps_per_s"] / one["steps_per_s"],
            "learner_updates_per_s_batch256": ups, "learner_device": "cuda" if torch.cuda.is_available() else "cpu",
            "broadcast_latency_ms": [1000 * x for x in two["latency_s"]],
            "broadcasts_received": two["broadcasts_received"],
            "peak_memory_mib": {"learner_process": _peak_mib(), "actors": one["peak_mib"] + two["peak_mib"]}}
