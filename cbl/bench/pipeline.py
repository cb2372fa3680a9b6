"""`cbl bench pipeline`: the distributed system's costs, measured in one run.

1. Actor overhead: control steps/s of one actor process (policy inference, Zenoh
   publishing, weight following) against the same episode environment stepped bare (zero
   Δθ, nothing sent) in a process of its own. The two run at the same time, one per core,
   over the same window, so the shared machine's drift hits both alike. Target: ≥ 0.95x.
2. Scaling: control steps/s and transitions/s with 1 and with 2 actor processes.
3. Learner: SAC updates/s at batch 256 on a filled replay buffer, with the method's SAC
   settings (as the run's learner has them), beside stable-baselines3's SAC at the same
   sizes where it is installed (`pip install .[bench]`), in alternating rounds. Target:
   at least 1.3x stable-baselines3.
4. Weight broadcast latency: publish-to-decode time of broadcasts (every 0.5 s) to 2
   actors; each actor reports the mean over the broadcasts it received.
5. Peak memory (VmHWM) of each actor process and of this process, which hosts the learner.

Rates are taken in steady state, between two readings of running counts `seconds` apart,
after every process has finished an episode. While actors run, the learner here only
ingests (no SAC updates), so the figures are the pipeline's own.
"""
from __future__ import annotations

import multiprocessing as mp
import resource
import time

import numpy as np

from cbl_core.waiting import wait_until


def _peak_mib(pid: int | None = None) -> float:
    if pid is None:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _bare_entry(run_config: dict, steps, stop) -> None:
    """The actor's environment stepped with zero Δθ, nothing published; `steps` counts
    control steps after the first (warm-up) episode."""
    import os

    os.environ["OMP_NUM_THREADS"] = "1"
    import torch

    import actors  # noqa: F401
    from actors.methods import constraint_for, make_method_env
    from actors.skill_episode import EpisodeConfig
    from cbl_core.skill_model import SkillModel

    torch.set_num_threads(1)
    task, method = run_config["task"], run_config["method"]
    cfg = EpisodeConfig.from_dict(run_config["episode_config"])
    env = make_method_env(task, method, SkillModel.from_dict(run_config["skill_model"]), cfg,
                          constraint_for(task, method, cfg))
    zero = np.zeros(env.action_space.shape, np.float32)
    episode = 0
    while not stop.is_set():
        env.reset(seed=1000 + episode)
        done = False
        while not done:
            _, _, term, trunc, info = env.step(zero)
            done = term or trunc
            if episode > 0:
                with steps.get_lock():
                    steps.value += info.get("steps", 1)
        episode += 1
    env.close()


class _Actors:
    """Actor processes against the in-process learner, read through their actor_stats."""

    def __init__(self, learner, run: str, zenoh_args: dict, run_config: dict):
        self.learner, self.run, self.zenoh_args, self.run_config = learner, run, zenoh_args, run_config
        self.procs: dict = {}

    def start(self, aid: str) -> None:
        from actors.actor_process import actor_main

        p = mp.get_context("spawn").Process(target=actor_main, daemon=True, args=(
            self.run, aid, self.zenoh_args, 7 + len(self.procs), self.run_config, False))
        p.start()
        self.procs[aid] = p

    def stats(self) -> dict:
        self.learner.ingest()
        stats = self.learner.actor_stats_copy()
        return {a: stats[a] for a in self.procs if a in stats}

    def wait_ready(self, extra=lambda: True, timeout: float = 180) -> None:
        # every process finished an episode
        if not wait_until(lambda: len(self.stats()) >= len(self.procs) and extra(), timeout, poll_s=0.05):
            raise RuntimeError(f"actors did not start within {timeout:.0f} s")

    def window(self, seconds: float, broadcast_every_s: float | None = None, bare=None) -> dict:
        first, b1, n1, t1 = self.stats(), (bare.value if bare else 0), self.learner.replay.inserted, time.perf_counter()
        last_broadcast = 0.0
        while time.perf_counter() - t1 < seconds:
            self.learner.ingest()
            if broadcast_every_s and time.perf_counter() - last_broadcast >= broadcast_every_s:
                last_broadcast = time.perf_counter()
                self.learner.broadcast()
            time.sleep(0.005)
        last, b2, t2 = self.stats(), (bare.value if bare else 0), time.perf_counter()
        dt = t2 - t1
        return {"steps_per_s": sum(last[a]["steps"] - first[a]["steps"] for a in self.procs) / dt,
                "transitions_per_s": (self.learner.replay.inserted - n1) / dt, "bare_steps_per_s": (b2 - b1) / dt,
                "latency_ms": [1000 * last[a]["weights_latency_s"] for a in self.procs],
                "broadcasts_received": [last[a]["weights_received"] for a in self.procs]}

    def stop(self) -> list:
        mem = [_peak_mib(p.pid) for p in self.procs.values()]
        self.learner.send_control("stop")
        for p in self.procs.values():
            p.join(timeout=20)
            if p.is_alive():
                p.kill()
        return mem


def _filled_replay(obs_dim: int, act_dim: int, n: int = 10_000):
    rng = np.random.default_rng(0)
    return (rng.normal(size=(n, obs_dim)).astype(np.float32), rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
            rng.normal(size=n).astype(np.float32), rng.normal(size=(n, obs_dim)).astype(np.float32),
            np.zeros(n, np.float32))


def _cbl_learner(obs_dim: int, act_dim: int, sac_cfg, batch: int):
    """A function running k SAC updates of the run's own learner settings (critics, policy
    delay) at `batch` on a filled replay buffer."""
    from dataclasses import replace

    from learner.replay import ReplayBuffer
    from learner.sac import SAC

    sac = SAC(obs_dim, act_dim, replace(sac_cfg, batch_size=batch), seed=0)
    rb = ReplayBuffer(20_000, obs_dim, act_dim, seed=0)
    rb.add_batch(*_filled_replay(obs_dim, act_dim))

    def run(k: int) -> None:
        for _ in range(k):
            sac.update(rb.sample(batch))
    return run


def _sb3_learner(obs_dim: int, act_dim: int, hidden: int, batch: int):
    """The same for stable-baselines3's SAC at the same sizes (obs, action, two hidden layers
    of `hidden`, batch), or None where it is not installed (an optional bench dependency:
    pip install .[bench]). Its environment only gives the spaces; nothing is simulated."""
    try:
        import gymnasium as gym
        from stable_baselines3 import SAC as SB3SAC
        from stable_baselines3.common.logger import configure
    except ImportError:
        return None

    class Spaces(gym.Env):
        observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32)

    model = SB3SAC("MlpPolicy", Spaces(), batch_size=batch, buffer_size=20_000, device="cpu", seed=0,
                   policy_kwargs={"net_arch": [hidden, hidden]}, verbose=0)
    model.set_logger(configure(None, []))
    obs, act, rew, nxt, done = _filled_replay(obs_dim, act_dim)
    rb, n = model.replay_buffer, len(rew)
    rb.observations[:n, 0], rb.actions[:n, 0], rb.rewards[:n, 0] = obs, act, rew
    rb.next_observations[:n, 0], rb.dones[:n, 0] = nxt, done
    rb.pos = n

    def run(k: int) -> None:
        model.train(gradient_steps=k, batch_size=batch)
    return run


def learner_speed(obs_dim: int, act_dim: int, sac_cfg, batch: int = 256, updates: int = 50,
                  rounds: int = 12) -> dict:
    """Updates/s of cbl's learner and of stable-baselines3's SAC (where installed), timed
    in alternating rounds in one process. Each round times both back to back, so the
    ratio of that pair sees the same machine; on a shared machine whose speed drifts by
    tens of percent within a minute, the median of the paired ratios is the figure that
    repeats (the best round of each, kept beside it, does not)."""
    runs = {"cbl": _cbl_learner(obs_dim, act_dim, sac_cfg, batch)}
    sb3 = _sb3_learner(obs_dim, act_dim, sac_cfg.hidden, batch)
    if sb3 is not None:
        runs["stable_baselines3"] = sb3
    rates = {name: [] for name in runs}
    for run in runs.values():
        run(20)  # warm-up
    for _ in range(rounds):
        for name, run in runs.items():
            t = time.perf_counter()
            run(updates)
            rates[name].append(updates / (time.perf_counter() - t))
    out = {"batch": batch, "rounds": rounds, "cbl_updates_per_s": float(np.median(rates["cbl"])),
           "cbl_best_updates_per_s": max(rates["cbl"]), "stable_baselines3_updates_per_s": None,
           "ratio_over_stable_baselines3": None}
    if sb3 is not None:
        theirs = rates["stable_baselines3"]
        out.update(stable_baselines3_updates_per_s=float(np.median(theirs)),
                   stable_baselines3_best_updates_per_s=max(theirs),
                   ratio_over_stable_baselines3=float(np.median(np.divide(rates["cbl"], theirs))))
    return out


def bench_pipeline(task: str, method: str, seconds: float = 15.0, progress: bool = True) -> dict:
    import torch

    from cbl_core.zenoh_session import free_local_endpoint
    from learner.learner import Learner

    from cbl.run.launcher import make_run_config
    from cbl_core.run_config import RunConfig

    say = print if progress else (lambda *a, **k: None)
    run_config, sac_cfg = make_run_config(RunConfig(task=task, method=method), progress)
    torch.set_num_threads(1)
    ctx = mp.get_context("spawn")
    endpoint, run = free_local_endpoint(), "bench"
    learner = Learner(run, run_config, sac_cfg, {"listen": [endpoint]})
    learner.broadcast()
    pool = _Actors(learner, run, {"connect": [endpoint]}, run_config)
    bare_steps, bare_stop = ctx.Value("q", 0), ctx.Event()
    bare = ctx.Process(target=_bare_entry, args=(run_config, bare_steps, bare_stop))
    try:
        say("starting a bare environment and one actor ...")
        bare.start()
        pool.start("bench-a0")
        pool.wait_ready(extra=lambda: bare_steps.value > 0)
        say(f"[1/4] bare environment and 1 actor side by side, {seconds:.0f} s ...")
        side = pool.window(seconds, bare=bare_steps)
        bare_stop.set()
        bare.join(timeout=30)
        say(f"[2/4] 1 actor alone, {seconds:.0f} s ...")
        one = pool.window(seconds)
        pool.start("bench-a1")
        pool.wait_ready()
        say(f"[3/4] 2 actors, weights broadcast every 0.5 s, {seconds:.0f} s ...")
        two = pool.window(seconds, broadcast_every_s=0.5)
        actor_mem = pool.stop()
    finally:
        if bare.is_alive():
            bare.kill()
        learner.close()
    say("[4/4] learner updates at batch 256 ...")
    spec = run_config["policy_spec"]
    speed = learner_speed(spec["obs_dim"], spec["act_dim"], sac_cfg)
    return {"task": task, "method": method, "seconds": seconds, "bare_steps_per_s": side["bare_steps_per_s"],
            "actor_steps_per_s": side["steps_per_s"],
            "actor_overhead_ratio": side["steps_per_s"] / side["bare_steps_per_s"],
            "one_actor": {"steps_per_s": one["steps_per_s"], "transitions_per_s": one["transitions_per_s"]},
            "two_actors": {"steps_per_s": two["steps_per_s"], "transitions_per_s": two["transitions_per_s"]},
            "scaling_2_over_1": two["steps_per_s"] / one["steps_per_s"],
            "learner_updates_per_s_batch256": speed["cbl_updates_per_s"], "learner_speed": speed,
            "learner_device": "cuda" if torch.cuda.is_available() else "cpu",
            "broadcast_latency_ms": two["latency_ms"], "broadcasts_received": two["broadcasts_received"],
            "peak_memory_mib": {"learner_process": _peak_mib(), "actors": actor_mem}}
