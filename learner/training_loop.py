"""The learner process's main loop: `cbl learner`, and the learner child of `cbl train`.

It drives a `Learner` until the first budget is reached (episodes, updates or seconds),
writes a row to `metrics.csv` every `report_every` seconds, shows a progress bar, and
writes the checkpoint `policy.pt` every `checkpoint_every` seconds and at the end. At the
end it tells every actor to stop (`control` `stop`) and writes `summary.json`.

Checkpoints hold the networks, optimisers, entropy temperature, counters, weights version,
the best validated actor and the replay buffer. They are written atomically (a crash
mid-write leaves the previous one intact); `resume=True` continues from them.
"""
from __future__ import annotations

import csv
import json
import time
from collections import deque
from pathlib import Path

from cbl_core.atomic import atomic_write_text
from cbl_core.errors import CBLError

from .checkpoint import load_checkpoint, save_checkpoint
from .learner_process import Learner
from .sac import SACConfig

WINDOW = 50  # episodes behind metrics.csv's success_rate, as in cbl train --local
METRICS = ["time", "episodes", "success_rate", "transitions", "updates", "weights_version",
           "policy_lag_mean", "rejected_messages", "actor_restarts"]


def _replay_to_torch(d: dict) -> dict:
    import torch
    return {k: (torch.from_numpy(v) if hasattr(v, "dtype") else v) for k, v in d.items()}


def _replay_from_torch(d: dict) -> dict:
    return {k: (v.numpy() if hasattr(v, "numpy") else v) for k, v in d.items()}


class SuccessWindow:
    """Success rate over the last `n` episodes or more, from running totals: the difference
    to the newest mark at least `n` episodes back (the start, until there is one)."""

    def __init__(self, n: int):
        self.n, self.marks = n, deque([(0, 0)])

    def rate(self, episodes: int, successes: int) -> float:
        self.marks.append((episodes, successes))
        while len(self.marks) > 1 and self.marks[1][0] <= episodes - self.n:
            self.marks.popleft()
        e0, s0 = self.marks[0]
        return (successes - s0) / (episodes - e0) if episodes > e0 else 0.0


def check_budgets(budget_episodes, budget_updates, budget_seconds) -> None:
    if all(b is None for b in (budget_episodes, budget_updates, budget_seconds)):
        raise CBLError("give a budget: --budget-episodes, --budget-updates or --budget-seconds")
    if budget_seconds is not None and budget_seconds <= 0:
        raise CBLError(f"--budget-seconds must be positive, got {budget_seconds}")


def run_learner(run: str, run_config: dict, sac_config: SACConfig, run_dir, budget_episodes: int | None = None,
                budget_updates: int | None = None, budget_seconds: float | None = None,
                zenoh_args: dict | None = None, resume: bool = False,
                progress: bool = True, report_every: float = 2.0, checkpoint_every: float = 180.0,
                broadcast_every: int = 50) -> dict:
    from tqdm import tqdm

    check_budgets(budget_episodes, budget_updates, budget_seconds)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    task, method, seed = run_config["task"], run_config["method"], run_config["seed"]
    data = None
    if resume:
        data = load_checkpoint(run_dir / "policy.pt", task=task, method=method)
        if "replay" not in data:
            raise CBLError(f"{run_dir / 'policy.pt'} holds no replay buffer to resume from")
    learner = Learner(run, run_config, sac_config, zenoh_args or {}, broadcast_every=broadcast_every, seed=seed)
    seconds_before = 0.0
    if data is not None:
        learner.sac.load_state_dict(data["sac"])
        learner.replay.load_state_dict(_replay_from_torch(data["replay"]))
        learner.version = int(data["counters"]["weights_version"])
        learner.before = {k: int(data["counters"].get(k, 0)) for k in learner.before}
        seconds_before = float(data["counters"].get("seconds", 0.0))
        if "actor_best" in data:
            sel = data.get("selection", {})
            learner.best = {"success": float(sel.get("validation_success", -1.0)), "version": -1,
                            "episodes": int(sel.get("validate_episodes", 0)),
                            "actor": {k: v.numpy() for k, v in data["actor_best"].items()}}
    learner.broadcast()  # version 1 (or resumed + 1): actors that already asked start from it
    t0 = time.perf_counter()

    def checkpoint() -> dict:
        import torch

        tot = learner.totals()
        counters = {"episodes": tot["episodes"], "successes": tot["successes"], "transitions": learner.replay.inserted,
                    "updates": learner.sac.updates, "seconds": seconds_before + time.perf_counter() - t0,
                    "weights_version": learner.version, "actor_restarts": tot["actor_restarts"]}
        payload = {"task": task, "method": method, "skill_model": run_config["skill_model"],
                   "episode_config": run_config["episode_config"], "sac_config": sac_config.to_dict(),
                   "sac": learner.sac.state_dict(), "seed": seed,
                   "replay": _replay_to_torch(learner.replay.state_dict()), "counters": counters}
        best = learner.best
        if best["actor"] is not None:
            payload["actor_best"] = {k: torch.from_numpy(v.copy()) for k, v in best["actor"].items()}
            payload["selection"] = {"validation_success": best["success"], "weights_version": best["version"],
                                    "validate_episodes": best["episodes"]}
        save_checkpoint(run_dir / "policy.pt", payload)
        return counters

    bar = tqdm(desc=f"learner {method} {task}", unit="ep", disable=not progress)
    fcsv = open(run_dir / "metrics.csv", "a" if resume else "w", newline="")
    writer = csv.DictWriter(fcsv, fieldnames=METRICS)
    if not resume:
        writer.writeheader()
    last_report = last_checkpoint = 0.0
    window = SuccessWindow(WINDOW)
    try:
        while True:
            if learner.step() == 0:
                time.sleep(0.002)
            now = time.perf_counter() - t0
            if now - last_checkpoint >= checkpoint_every:
                last_checkpoint = now
                checkpoint()
            tot = learner.totals()
            done = ((budget_episodes is not None and tot["episodes"] >= budget_episodes)
                    or (budget_updates is not None and learner.sac.updates >= budget_updates)
                    or (budget_seconds is not None and now >= budget_seconds))
            if now - last_report >= report_every or done:
                last_report = now
                lag = learner.policy_lag()["mean"]
                row = {"time": round(seconds_before + now, 2), "episodes": tot["episodes"],
                       "success_rate": round(window.rate(tot["episodes"], tot["successes"]), 4),
                       "transitions": learner.replay.inserted, "updates": learner.sac.updates,
                       "weights_version": learner.version, "policy_lag_mean": "" if lag is None else round(lag, 3),
                       "rejected_messages": learner.rejects.total, "actor_restarts": tot["actor_restarts"]}
                writer.writerow(row)
                fcsv.flush()
                bar.n = tot["episodes"]
                bar.set_postfix(success=f"{row['success_rate']:.0%}", tps=f"{row['transitions'] / max(now, 1e-9):.1f}",
                                ups=f"{row['updates'] / max(now, 1e-9):.1f}", lag=row["policy_lag_mean"],
                                actors=len(learner.actor_stats))
            if done:
                break
    finally:
        bar.close()
        fcsv.close()
        learner.send_control("stop")
        counters = checkpoint()
        rejected = learner.rejects.total
        best = learner.best
        learner.close()
    summary = {"task": task, "method": method, "run": run, **counters, "rejected_messages": rejected,
               "actors_seen": len(learner.actor_stats),
               "selection": None if best["actor"] is None else {"validation_success": best["success"],
                                                                "weights_version": best["version"]},
               "checkpoint": str(run_dir / "policy.pt"), "metrics": str(run_dir / "metrics.csv")}
    atomic_write_text(run_dir / "summary.json", json.dumps(summary, indent=2))
    return summary
