"""`cbl train` without --local, `cbl learner` and `cbl actors`: wiring of the roles.

`cbl train` on one host is `cbl learner` plus `cbl actors` on loopback: the launcher
starts the learner as a child process (`spawn`) listening on `tcp/127.0.0.1:7447` by
default (so other processes on the machine can join the run), and supervises N actor
processes beside it (actors/supervisor.py) until the learner reaches its budget. Zenoh
runs in peer mode with no router. Then the launcher evaluates the checkpoint.

The launcher builds what every role needs before any starts: the base skill model and,
for the constrained methods, the HAP roadmap cache. The learner serves these to the
actors as the run's `run_config`.
"""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import re
import sys
from pathlib import Path

from actors.ee_delta_env import ACT_DIM as EE_ACT_DIM, OBS_DIM as EE_OBS_DIM
from actors.envs import check_seed, check_task
from actors.methods import LEARNING, check_method, constraint_for
from actors.skill_episode import EpisodeConfig, default_config, observation_dim
from actors.skills import base_skill_model
from cbl_core.errors import CBLError
from learner.configs import sac_config
from learner.learner_process import policy_spec
from learner.training_loop import check_budgets


DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
VALIDATION = {"every": 50, "episodes": 20}  # per validating actor; local training: 20 ICs / 100 episodes


def default_actors() -> int:
    return max(1, (os.cpu_count() or 2) - 1)


def run_id_for(run_dir) -> str:
    """A Zenoh-safe run id from the run directory's name."""
    name = re.sub(r"[^A-Za-z0-9_.-]", "-", Path(run_dir).resolve().name).strip("-.")
    return name or "run"


def make_run_config(task: str, method: str, seed: int, progress: bool = True, checkpoint: dict | None = None):
    """(run_config, sac_config) for a new run, or for one resumed from `checkpoint`."""
    from learner.sac import SACConfig

    check_task(task), check_method(method), check_seed(seed)
    if method not in LEARNING:
        raise CBLError(f"method {method} does not learn; evaluate it with cbl eval")
    constraint_for(task, method)  # builds (or finds) the roadmap once, before the actors need it
    if checkpoint is not None:
        skill_model, episode_config = checkpoint["skill_model"], checkpoint["episode_config"]
        sac_cfg = SACConfig(**checkpoint["sac_config"])
    else:
        skill_model = base_skill_model(task, progress=progress).to_dict()
        episode_config = default_config(task, training=True).to_dict()
        sac_cfg = sac_config(method)
    if method == "sac":
        obs_dim, act_dim = EE_OBS_DIM, EE_ACT_DIM
    else:
        act_dim = _theta_dim(skill_model)
        obs_dim = observation_dim(EpisodeConfig(**episode_config), act_dim)
    cfg = {"task": task, "method": method, "seed": seed, "skill_model": skill_model,
           "episode_config": episode_config, "policy_spec": policy_spec(obs_dim, act_dim, sac_cfg),
           "validation": dict(VALIDATION)}
    return cfg, sac_cfg


def _theta_dim(skill_model: dict) -> int:
    from cbl_core.skill_model import SkillModel

    return SkillModel.from_dict(skill_model).theta_dim()


def resume_checkpoint(run_dir) -> dict:
    from learner.checkpoint import load_checkpoint

    return load_checkpoint(Path(run_dir) / "policy.pt")


# ----------------------------------------------------------------------------- cbl train
def train_distributed(task: str, method: str, actors: int, run_dir, budget_episodes: int | None = None,
                      budget_updates: int | None = None, budget_seconds: float | None = None,
                      listen: str = DEFAULT_LISTEN, seed: int = 0, run: str | None = None,
                      progress: bool = True, report_every: float = 2.0, checkpoint_every: float = 180.0,
                      resume: bool = False, broadcast_every: int = 50, checkpoint: dict | None = None) -> dict:
    from actors.supervisor import ActorSupervisor

    if actors < 1:
        raise CBLError(f"--actors must be at least 1, got {actors}")
    check_budgets(budget_episodes, budget_updates, budget_seconds)
    run_dir = Path(run_dir)
    if not resume:
        checkpoint = None
    elif checkpoint is None:  # the CLI passes the one it already read
        checkpoint = resume_checkpoint(run_dir)
    if checkpoint is not None:
        task, method, seed = checkpoint["task"], checkpoint["method"], int(checkpoint.get("seed", seed))
    run_config, sac_cfg = make_run_config(task, method, seed, progress, checkpoint)
    run = run or run_id_for(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    ctx = mp.get_context("spawn")
    learner = ctx.Process(target=_learner_entry, name="learner", kwargs=dict(
        run=run, run_config=run_config, sac_config=sac_cfg, run_dir=str(run_dir),
        budget_episodes=budget_episodes, budget_updates=budget_updates, budget_seconds=budget_seconds,
        zenoh_args={"listen": [listen]}, resume=resume, progress=progress, report_every=report_every,
        checkpoint_every=checkpoint_every, broadcast_every=broadcast_every, threads=max(1, (os.cpu_count() or 2) - actors),
        error_file=str(run_dir / ".learner-error")))
    for stale in ("summary.json", ".learner-error"):
        (run_dir / stale).unlink(missing_ok=True)
    learner.start()
    try:
        sup = ActorSupervisor({"connect": [listen.replace("0.0.0.0", "127.0.0.1")]}, actors, run=run, id_prefix="actor",
                              base_seed=seed, run_dir=run_dir, supervisor_id="launcher",
                              abort=lambda: not learner.is_alive())
        try:
            sup.run_until_stopped(should_stop=lambda: not learner.is_alive(),
                                  log=(lambda m: print(m, file=sys.stderr)) if progress else (lambda m: None))
        finally:
            sup.close()
        learner.join(timeout=120)
    except CBLError:
        learner.join(timeout=10)
        if learner.exitcode in (None, 0):
            raise
        # The learner failed first (the supervisor only saw it go): its reason is the one to give.
    finally:
        if learner.is_alive():
            learner.terminate()
            learner.join(timeout=10)
    if learner.exitcode != 0:
        err = run_dir / ".learner-error"
        why = err.read_text().strip() if err.exists() else f"exit code {learner.exitcode}"
        err.unlink(missing_ok=True)
        raise CBLError(f"the learner failed: {why}")
    summary = json.loads((run_dir / "summary.json").read_text())
    summary["actors"] = actors
    plot_run(run_dir, f"{method} on {task}, {actors} actor{'' if actors == 1 else 's'}")
    return summary


def plot_run(run_dir, title: str) -> None:
    """RUN_DIR/learning_curve.png from the distributed metrics.csv: training success (moving
    50 episodes) against episodes, and updates and weights version against time."""
    import csv

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cbl_core.atomic import atomic_path

    rows = list(csv.DictReader(open(Path(run_dir) / "metrics.csv")))
    if not rows:
        return
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.6), dpi=110)
    a.plot([int(r["episodes"]) for r in rows], [float(r["success_rate"]) for r in rows])
    a.set_xlabel("training episodes (all actors)"), a.set_ylabel("success (moving 50 episodes)")
    a.set_ylim(-0.02, 1.02), a.grid(alpha=0.3)
    t = [float(r["time"]) for r in rows]
    b.plot(t, [int(r["updates"]) for r in rows], label="SAC updates")
    b.plot(t, [int(r["transitions"]) for r in rows], label="transitions")
    b.set_xlabel("seconds"), b.grid(alpha=0.3), b.legend(fontsize=8)
    fig.suptitle(title)
    with atomic_path(Path(run_dir) / "learning_curve.png") as tmp:
        fig.savefig(tmp, format="png", bbox_inches="tight")
    plt.close(fig)


def _learner_entry(threads: int, error_file: str, **kwargs) -> None:
    """The learner child. Its one-line reason for failing goes to `error_file`, and the
    launcher reports it (so the user sees one line, not one per process)."""
    import torch

    from learner.training_loop import run_learner

    torch.set_num_threads(threads)
    try:
        run_learner(**kwargs)
    except Exception as e:  # noqa: BLE001 - the launcher turns it into the CLI's one line
        msg = str(e) if isinstance(e, CBLError) else f"{e.__class__.__name__}: {e}"
        Path(error_file).write_text(" ".join(msg.split()))
        sys.exit(2)
    except KeyboardInterrupt:
        sys.exit(130)
