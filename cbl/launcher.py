"""`cbl train` without --local: the learner in this process, N actor processes beside it,
all on Zenoh in peer mode over loopback (`tcp/127.0.0.1:7447` by default).

The launcher builds what every actor needs before any starts: the base skill model and,
for the constrained methods, the HAP roadmap cache. It then starts the actors with the
`spawn` start method. It drives the learner's loop, writes a metrics row to
`metrics.csv` every `report_every` seconds, and restarts an actor that exits, with
backoff (1, 2, 4 ... s), counting the restarts. It stops at the first budget reached
(episodes, updates or seconds), tells the actors to stop, saves `policy.pt`, and
evaluates.

Checkpoints (`policy.pt`, atomic) are written every `checkpoint_every` seconds and at the
end. They hold the networks, optimisers, temperature, counters, weights version and the
replay buffer, and `resume=True` (`cbl train --resume D`) continues from them.

(Still to come in issue 5: liveliness-based supervision, `cbl learner` / `cbl actors` /
`cbl router` / `cbl status` for many hosts, and `cbl bench pipeline`.)
"""
from __future__ import annotations

import csv
import json
import multiprocessing as mp
import os
import time
from pathlib import Path

from actors.envs import check_seed, check_task
from actors.methods import LEARNING, check_method, constraint_for
from actors.skill_episode import default_config
from actors.skills import base_skill_model
from cbl_core import wire
from cbl_core.atomic import atomic_write_text
from cbl_core.errors import CBLError
from learner.checkpoint import save_checkpoint
from learner.learner_process import Learner, policy_spec

from .local_training import _sac_config

METRICS = ["time", "episodes", "success_rate", "transitions", "updates", "weights_version",
           "policy_lag_mean", "rejected_messages", "actor_restarts"]


def default_actors() -> int:
    return max(1, (os.cpu_count() or 2) - 1)


def _replay_to_torch(d: dict) -> dict:
    import torch
    return {k: (torch.from_numpy(v) if hasattr(v, "dtype") else v) for k, v in d.items()}


def _replay_from_torch(d: dict) -> dict:
    return {k: (v.numpy() if hasattr(v, "numpy") else v) for k, v in d.items()}


def train_distributed(task: str, method: str, actors: int, run_dir, budget_episodes: int | None = None,
                      budget_updates: int | None = None, budget_seconds: float | None = None,
                      listen: str = "tcp/127.0.0.1:7447", seed: int = 0, run: str | None = None,
                      progress: bool = True, report_every: float = 2.0, checkpoint_every: float = 180.0,
                      resume: bool = False) -> dict:
    from tqdm import tqdm

    check_task(task), check_method(method), check_seed(seed)
    if method not in LEARNING:
        raise CBLError(f"method {method} does not learn; evaluate it with cbl eval")
    if actors < 1:
        raise CBLError(f"--actors must be at least 1, got {actors}")
    if not any(b is not None for b in (budget_episodes, budget_updates, budget_seconds)):
        raise CBLError("give a budget: --budget-episodes, --budget-updates or --budget-seconds")
    run = run or f"run{os.getpid()}"
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    model = base_skill_model(task, progress=progress)
    constraint_for(task, method)  # builds (or finds) the roadmap once, before the actors need it
    cfg = default_config(task, training=True)
    sac_cfg = _sac_config(method)
    obs_dim, act_dim = (9, 6) if method == "sac" else (6, model.theta_dim())
    learner = Learner(run, obs_dim, act_dim, sac_cfg, listen=[listen], seed=seed)
    episodes_before = 0
    if resume:
        from learner.checkpoint import load_checkpoint

        data = load_checkpoint(run_dir / "policy.pt", task=task, method=method)
        if "replay" not in data:
            raise CBLError(f"{run_dir / 'policy.pt'} holds no replay buffer to resume from")
        learner.sac.load_state_dict(data["sac"])
        learner.replay.load_state_dict(_replay_from_torch(data["replay"]))
        learner.version = int(data["counters"]["weights_version"])
        learner.broadcast()  # version + 1: actors start from the resumed weights
        episodes_before = int(data["counters"]["episodes"])
    connect = [listen.replace("0.0.0.0", "127.0.0.1")]
    ctx = mp.get_context("spawn")
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    def start(i: int, generation: int):
        aid = f"actor{i}" + (f"r{generation}" if generation else "")
        p = ctx.Process(target=_actor_entry, daemon=True, name=aid, args=(
            run, aid, task, method, connect, seed * 1000 + i * 100 + generation, model.to_dict(),
            cfg.to_dict(), policy_spec(learner.sac)))
        p.start()
        return p

    def write_pids():
        # Which process is which actor, for operators (and the supervision test).
        atomic_write_text(run_dir / "actors.json", json.dumps({p.name: p.pid for p in procs.values()}))

    procs = {i: start(i, 0) for i in range(actors)}
    write_pids()
    generation = {i: 0 for i in range(actors)}
    restart_at: dict = {}
    restarts = 0
    t0 = time.perf_counter()
    last_report = 0.0
    rows = []
    bar = tqdm(desc=f"train {method} {task} ({actors} actors)", unit="ep", disable=not progress)
    fcsv = open(run_dir / "metrics.csv", "a" if resume else "w", newline="")
    writer = csv.DictWriter(fcsv, fieldnames=METRICS)
    if not resume:
        writer.writeheader()
    last_checkpoint = 0.0

    def checkpoint() -> dict:
        """Write policy.pt atomically; returns the counters it holds."""
        tot = learner.totals()
        counters = {"episodes": episodes_before + tot["episodes"], "transitions": learner.replay.inserted,
                    "updates": learner.sac.updates, "seconds": time.perf_counter() - t0,
                    "weights_version": learner.version, "actor_restarts": restarts}
        save_checkpoint(run_dir / "policy.pt", {
            "task": task, "method": method, "skill_model": model.to_dict(), "episode_config": cfg.to_dict(),
            "sac_config": sac_cfg.to_dict(), "sac": learner.sac.state_dict(), "seed": seed,
            "replay": _replay_to_torch(learner.replay.state_dict()), "counters": counters})
        return counters
    try:
        while True:
            if learner.step() == 0:
                time.sleep(0.002)
            now = time.perf_counter() - t0
            for i, p in procs.items():  # supervision: restart what exited, with backoff
                if not p.is_alive():
                    if i not in restart_at:
                        restart_at[i] = now + min(30.0, 2.0 ** min(generation[i], 5))
                    elif now >= restart_at[i]:
                        del restart_at[i]
                        generation[i] += 1
                        restarts += 1
                        procs[i] = start(i, generation[i])
                        write_pids()
            tot = learner.totals()
            tot["episodes"] += episodes_before
            if now - last_checkpoint >= checkpoint_every:
                last_checkpoint = now
                checkpoint()
            done = ((budget_episodes is not None and tot["episodes"] >= budget_episodes)
                    or (budget_updates is not None and learner.sac.updates >= budget_updates)
                    or (budget_seconds is not None and now >= budget_seconds))
            if now - last_report >= report_every or done:
                last_report = now
                row = {"time": round(now, 2), "episodes": tot["episodes"],
                       "success_rate": round(tot["successes"] / max(1, tot["episodes"]), 4),
                       "transitions": learner.replay.inserted, "updates": learner.sac.updates,
                       "weights_version": learner.version, "policy_lag_mean": learner.policy_lag()["mean"],
                       "rejected_messages": learner.rejects.total, "actor_restarts": restarts}
                writer.writerow(row)
                fcsv.flush()
                rows.append(row)
                bar.n = tot["episodes"]
                bar.set_postfix(success=f"{row['success_rate']:.0%}", tps=f"{row['transitions'] / max(now, 1e-9):.1f}",
                                ups=f"{row['updates'] / max(now, 1e-9):.1f}", lag=row["policy_lag_mean"])
                bar.refresh()
            if done:
                break
    finally:
        bar.close()
        fcsv.close()
        learner.session.put(wire.key(run, "control"), wire.encode("control", "launcher", run=run, command="stop"))
        for p in procs.values():
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()
        counters = checkpoint()
        learner.close()
    summary = {"task": task, "method": method, "actors": actors, "run": run, **counters,
               "rejected_messages": learner.rejects.total, "checkpoint": str(run_dir / "policy.pt")}
    atomic_write_text(run_dir / "summary.json", json.dumps(summary, indent=2))
    return summary


def _actor_entry(*args):
    from actors.actor_process import actor_main

    actor_main(*args)
