"""The one training core: the run loop every training path shares, whatever the transport.

`run_training` drives a `Learner` until the first budget is reached (episodes, updates
or seconds): it calls `drive()` (the distributed learner: one learner step; one-process
training: one actor episode, then every update it allows), writes a row to `metrics.csv`
(and TensorBoard, learner/metrics.py) every `report_every` seconds and every `log_every`
episodes, shows a progress bar, and writes the checkpoint `policy.pt` every
`checkpoint_every` seconds and at the end, and broadcasts the actors' acks every ACK_EVERY
seconds and after every checkpoint (cbl_core.delivery). At the end it tells every actor to stop
(`control` `stop`), and writes `summary.json` and `learning_curve.png`.

`run_learner` is the distributed learner (`cbl learner`, and the learner child of
`cbl train`): the same core over Zenoh. `cbl train --local` is the same core over the
in-process transport (cbl/run/launcher.py's `train_local`).

Checkpoints hold the networks, optimisers, entropy temperature, counters, weights version,
the best validated actor and the replay buffer. They are written atomically (a crash
mid-write leaves the previous one intact); `resume=True` continues from them.
"""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable

from cbl_core import wire
from cbl_core.atomic import atomic_write_text
from cbl_core.checkpoint import load_checkpoint, save_checkpoint
from cbl_core.errors import CBLError
from cbl_core.run_config import RunConfig

from .learner import Learner
from .metrics import WINDOW, EpisodeWindow, MetricsLog, RATES, plot_learning_curve
from .sac import SACConfig

COUNT_KEYS = wire.EPISODE_COUNTS  # an actor_stats' counts
# s between checkpoints: a learner crash loses at most this much learning (updates), and no
# transitions (the actors' spools hold them until a checkpoint has them: cbl_core.delivery).
# A checkpoint with a full replay (100,000 SAC-GMM rows, 48 MB) takes 0.1-0.3 s here: under
# 1% of the learner's time (docs/reliability.md).
CHECKPOINT_EVERY = 30.0
ACK_EVERY = 1.0
# At the end of a distributed run: after `stop`, the learner keeps storing what arrives
# (the actors' last messages, and what their spools send again) until nothing came for
# DRAIN_QUIET_S or DRAIN_S passed, and only then writes its last checkpoint.
DRAIN_S, DRAIN_QUIET_S = 5.0, 1.0  # s between `acks` broadcasts (also one after every checkpoint): cbl_core.delivery


def _replay_to_torch(d: dict) -> dict:
    import torch
    return {k: (torch.from_numpy(v) if hasattr(v, "dtype") else v) for k, v in d.items()}


def _replay_from_torch(d: dict) -> dict:
    return {k: (v.numpy() if hasattr(v, "numpy") else v) for k, v in d.items()}


def restore(learner: Learner, data: dict) -> float:
    """Load a checkpoint's state into `learner`; returns the seconds it had trained."""
    if "replay" not in data:
        raise CBLError("the checkpoint holds no replay buffer to resume from")
    learner.sac.load_state_dict(data["sac"])
    learner.replay.load_state_dict(_replay_from_torch(data["replay"]))
    learner.version = int(data["counters"]["weights_version"])
    learner.ledger.restore(data.get("deliveries", {}))  # what the replay holds of each actor
    learner.ledger.duplicates = int(data["counters"].get("duplicates", 0))
    learner.ledger.out_of_order = int(data["counters"].get("out_of_order", 0))
    # Each actor's counts as the checkpoint saw them, and the rest (actors gone before) in
    # `before`: a live actor's next report replaces its entry, so nothing counts twice.
    saved = {str(a): {k: int(c.get(k, 0)) for k in COUNT_KEYS} for a, c in data.get("actor_counts", {}).items()}
    # (a checkpoint from before a count existed leaves that count out: it starts from 0)
    learner.restore_counts(saved, {k: int(data["counters"][k]) - sum(c[k] for c in saved.values())
                                   for k in COUNT_KEYS if k in data["counters"]})
    if "actor_best" in data:
        sel = data.get("selection", {})
        learner.best = {"success": float(sel.get("validation_success", -1.0)), "version": -1,
                        "episodes": int(sel.get("validate_episodes", 0)), "at_episode": int(sel.get("episode", 0)),
                        "actor": {k: v.numpy() for k, v in data["actor_best"].items()}}
    return float(data["counters"].get("seconds", 0.0))


def checkpoint_payload(learner: Learner, seconds: float) -> dict:
    """What policy.pt holds: everything `cbl eval`, `cbl refine` and a resume need."""
    import torch

    rc, tot = learner.run_config, learner.totals()
    counters = {**{k: tot[k] for k in COUNT_KEYS}, "transitions": learner.replay.inserted,
                "updates": learner.sac.updates, "seconds": seconds, "weights_version": learner.version,
                "actor_restarts": tot["actor_restarts"], "duplicates": learner.ledger.duplicates,
                "out_of_order": learner.ledger.out_of_order}
    payload = {"task": rc["task"], "method": rc["method"], "seed": rc["seed"], "config": rc.get("config"),
               "skill_model": rc["skill_model"],
               "episode_config": rc["episode_config"], "sac_config": learner.config.to_dict(),
               "sac": learner.sac.state_dict(), "replay": _replay_to_torch(learner.replay.state_dict()),
               "deliveries": learner.ledger.snapshot(), "counters": counters,
               "actor_counts": {a: {k: int(f[k]) for k in COUNT_KEYS} for a, f in learner.actor_stats_copy().items()}}
    best = learner.best
    if best["actor"] is not None:
        payload["actor_best"] = {k: torch.from_numpy(v.copy()) for k, v in best["actor"].items()}
        payload["selection"] = {"validation_success": best["success"], "weights_version": best["version"],
                                "episode": best["at_episode"], "validate_episodes": best["episodes"]}
    return payload


def run_training(learner: Learner, run_dir, drive: Callable[[], object], budget_episodes: int | None = None,
                 budget_updates: int | None = None, budget_seconds: float | None = None, resume: bool = False,
                 progress: bool = True, report_every: float | None = 2.0, log_every: int | None = None,
                 checkpoint_every: float | None = CHECKPOINT_EVERY, title: str | None = None,
                 drain: bool = False, append_metrics: bool = False) -> dict:
    """`append_metrics`: metrics.csv goes on after its rows even without `resume` (a
    supervisor's restart of a learner that died before its first checkpoint)."""
    from tqdm import tqdm

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    rc = learner.run_config
    task, method = rc["task"], rc["method"]
    seconds_before = 0.0
    if resume:
        seconds_before = restore(learner, load_checkpoint(run_dir / "policy.pt", task=task, method=method))
    learner.broadcast()  # version 1 (or resumed + 1): actors that already asked start from it
    t0 = time.perf_counter()

    def checkpoint() -> dict:
        payload = checkpoint_payload(learner, seconds_before + time.perf_counter() - t0)
        save_checkpoint(run_dir / "policy.pt", payload)
        learner.ledger.checkpointed(payload["deliveries"])  # now the actors may let these go
        learner.publish_acks()
        return payload["counters"]

    bar = tqdm(total=budget_episodes, desc=f"train {method} {task}", unit="ep", disable=not progress)
    log = MetricsLog(run_dir, resume=resume or append_metrics)
    window = EpisodeWindow(WINDOW)
    last_report = last_checkpoint = last_ack = 0.0
    logged_bucket, shown_validation = 0, None
    try:
        while True:
            drive()
            now = time.perf_counter() - t0
            if checkpoint_every and now - last_checkpoint >= checkpoint_every:
                last_checkpoint = now
                checkpoint()
            if now - last_ack >= ACK_EVERY:
                last_ack = now
                learner.publish_acks()
            tot = learner.totals()
            spent = max(tot["episodes"] / budget_episodes if budget_episodes else 0.0,
                        learner.sac.updates / budget_updates if budget_updates else 0.0,
                        (seconds_before + now) / (seconds_before + budget_seconds) if budget_seconds else 0.0)
            learner.sac.set_progress(spent)
            done = ((budget_episodes is not None and tot["episodes"] >= budget_episodes)
                    or (budget_updates is not None and learner.sac.updates >= budget_updates)
                    or (budget_seconds is not None and now >= budget_seconds))
            if done and drain:  # the actors' last messages go in before the last row and checkpoint
                learner.send_control("stop")
                drain_transitions(learner)
                tot = learner.totals()
            due = ((report_every and now - last_report >= report_every)
                   or (log_every and tot["episodes"] // log_every > logged_bucket))
            if due or done:
                last_report = now
                logged_bucket = tot["episodes"] // log_every if log_every else 0
                val = learner.last_validation
                lag = learner.policy_lag()["mean"]
                row = {"time": seconds_before + now, "episodes": tot["episodes"], "transitions": learner.replay.inserted,
                       "updates": learner.sac.updates, "weights_version": learner.version,
                       **window.rates(tot["episodes"], {r: tot[c] for r, c in RATES.items()}),
                       "alpha": learner.sac.alpha,
                       "validation_success": val[1] if val is not None and val is not shown_validation else None,
                       "policy_lag_mean": lag, "rejected_messages": learner.rejects.total,
                       "actor_restarts": tot["actor_restarts"]}
                shown_validation = val
                log.write(row)
                bar.n = tot["episodes"]
                bar.set_postfix(success=f"{row['success_rate']:.0%}", tps=f"{row['transitions'] / max(now, 1e-9):.1f}",
                                ups=f"{row['updates'] / max(now, 1e-9):.1f}", actors=len(learner.actor_stats))
            if done:
                break
    finally:
        bar.close()
        log.close()
        learner.send_control("stop")
        counters = checkpoint()
        best = learner.best
    summary = {"task": task, "method": method, "run": learner.run, "seed": rc["seed"], "config": rc.get("config"),
               **counters,
               "final_success_rate": log.rows[-1]["success_rate"] if log.rows else 0.0,
               "rejected_messages": learner.rejects.total, "rate_limited": learner.rate_limit.dropped,
               "actors_seen": len(learner.actor_stats),
               "first_transitions_s": learner.first_transitions_s,
               "limits": {"replay_capacity": learner.replay.capacity, "max_message_bytes": learner.rejects.max_bytes,
                          "max_messages_per_s": learner.rate_limit.max_per_s},
               "selection": None if best["actor"] is None else {
                   "validation_success": best["success"], "weights_version": best["version"],
                   "episode": best["at_episode"]},
               "checkpoint": str(run_dir / "policy.pt"), "metrics": str(run_dir / "metrics.csv")}
    atomic_write_text(run_dir / "summary.json", json.dumps(summary, indent=2))
    plot_learning_curve(run_dir, title or f"{method} on {task}")
    return summary


def drain_transitions(learner: Learner, seconds: float = DRAIN_S, quiet: float = DRAIN_QUIET_S) -> int:
    """Store what still arrives after `stop` (acking it, so the actors' spools send what
    is missing) until nothing came for `quiet` s, or `seconds` passed; returns the rows."""
    t0 = last_new = last_ack = time.monotonic()
    rows = 0
    while (now := time.monotonic()) - t0 < seconds and now - last_new < quiet:
        n = learner.ingest()
        if n:
            rows, last_new = rows + n, now
        if now - last_ack >= 0.25:
            last_ack = now
            learner.publish_acks()
        time.sleep(0.01)
    return rows


def run_learner(run: str, run_config: dict, sac_config: SACConfig, zenoh_args: dict | None = None,
                resume: bool = False, progress: bool = True, report_every: float = 2.0,
                checkpoint_every: float = CHECKPOINT_EVERY, append_metrics: bool = False) -> dict:
    """The distributed learner: the core over Zenoh, stepping as transitions arrive, under
    the run's settings (`run_config["config"]`, a RunConfig's dict: its directory, budgets,
    broadcast interval and message bound)."""
    config = RunConfig.from_dict(run_config["config"], "the run's config").require_run().require_budget()
    learner = Learner(run, run_config, sac_config, zenoh_args or {}, broadcast_every=config.broadcast_every,
                      seed=run_config["seed"], max_message_bytes=config.max_message_bytes,
                      max_messages_per_s=config.max_messages_per_s)

    def drive():
        if learner.step() == 0:
            time.sleep(0.002)

    try:
        return run_training(learner, config.run_dir, drive, **config.budgets, resume=resume,
                            progress=progress, report_every=report_every, checkpoint_every=checkpoint_every,
                            drain=True, append_metrics=append_metrics)
    finally:
        learner.close()
