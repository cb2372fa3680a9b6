"""`cbl experiment exploration`: does the constraint matter when exploration is wide?

The paper's mechanism (section V-F): exploring far outside the demonstrated trajectories
collapses unconstrained SAC-GMM, and constraining the exploration to the baseline poses,
or to the HAP roadmap, keeps it learning. This sweep tests it directly. For each
exploration scale sigma, the three SAC-GMM methods train (`cbl train --local`, the same
budget) with the actor's initial std sigma and an entropy target that keeps it there:
|A| times the entropy of N(0, sigma^2). sigma = 0.1 is the learner's default, 1.0 the
widest (tanh of N(0, 1) covers [-1, 1]). Per run: training success and collisions (and
violations) over all its episodes, and the evaluation success of its final weights on
held-out ICs. Resumable like table1: a run with its eval.json is kept.

Writes DIR/exploration.json and DIR/exploration.png.
"""
from __future__ import annotations

import json
import shutil
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from actors.envs import check_task
from cbl_core.atomic import atomic_path, atomic_write_text
from cbl_core.errors import CBLError

from cbl.experiments.provenance import git_commit
from cbl.experiments.table1 import COLUMN_NAMES, finished_run

METHODS = ("sac-gmm", "sac-gmm-baseline-poses", "sac-gmm-hap")
SCALES = (0.1, 0.3, 1.0)


def entropy_target(sigma: float, act_dim: int) -> float:
    """|A| x the differential entropy of N(0, sigma^2): SAC's target for that spread."""
    return float(act_dim * 0.5 * np.log(2 * np.pi * np.e * sigma ** 2))


def _run_one(task, method, sigma, seed, run_dir: Path, episodes, eval_episodes, eval_seed, progress) -> dict:
    from actors.evaluation import evaluate
    from actors.skill_episode import default_config, scene_dim
    from actors.skills import base_skill_model
    from learner.configs import sac_config

    from cbl.run.launcher import train_local
    from cbl_core.run_config import RunConfig

    done = run_dir / "eval.json"
    record = finished_run(run_dir, episodes, eval_episodes)
    if record is not None:
        return record
    if run_dir.exists():
        shutil.rmtree(run_dir)
    act_dim = base_skill_model(task).theta_dim()
    scene = scene_dim(default_config(task, training=True))  # what make_run_config standardises too
    cfg = replace(sac_config(method, scene_dim=scene), init_std=sigma, target_entropy=entropy_target(sigma, act_dim))
    t0 = time.perf_counter()
    s = train_local(RunConfig(task=task, method=method, run_dir=str(run_dir), seed=seed, local=True,
                              episodes=episodes).checked(), progress=progress, sac_config=cfg)
    ev = evaluate(task, method, run_dir / "policy.pt", eval_episodes, eval_seed, which="final")
    n = max(1, s["episodes"])
    record = {"task": task, "method": method, "sigma": sigma, "seed": seed, "episodes": s["episodes"],
              "train_success": s["successes"] / n, "train_collisions": s["collisions"] / n,
              "train_violations": s["violations"] / n, "eval_success": ev["success_rate"],
              "target_entropy": cfg.target_entropy, "budget_episodes": episodes, "eval_episodes": eval_episodes,
              "train_seconds": round(time.perf_counter() - t0, 1),
              "run_dir": str(run_dir)}
    atomic_write_text(done, json.dumps(record, indent=1))
    return record


def exploration_sweep(task: str, out_dir, scales=SCALES, methods=METHODS, episodes: int = 1000, seeds: int = 1,
                      eval_episodes: int = 50, eval_seed: int = 99, progress: bool = True) -> dict:
    check_task(task)
    if episodes < 1 or seeds < 1 or eval_episodes < 1:
        raise CBLError("--episodes, --seeds and --eval-episodes must be at least 1")
    for m in methods:
        if m not in METHODS:
            raise CBLError(f"the sweep compares {', '.join(METHODS)}; got {m!r}")
    for sigma in scales:
        if not (np.isfinite(sigma) and 0 < sigma <= 5):
            raise CBLError(f"exploration scales are stds in (0, 5], got {sigma}")
    out_dir = Path(out_dir)
    runs = []
    for method in methods:
        for sigma in scales:
            for seed in range(seeds):
                run_dir = out_dir / "runs" / method / f"std-{sigma:g}" / f"seed-{seed}"
                if progress:
                    print(f"[exploration] {method} std {sigma:g} seed {seed} ...", flush=True)
                runs.append(_run_one(task, method, sigma, seed, run_dir, episodes, eval_episodes, eval_seed,
                                     progress))
    res = {"task": task, "scales": list(scales), "methods": list(methods), "episodes": episodes, "seeds": seeds,
           "eval_episodes": eval_episodes, "eval_seed": eval_seed, "git_commit": git_commit(), "runs": runs}
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_dir / "exploration.json", json.dumps(res, indent=1))
    plot_exploration(res, out_dir / "exploration.png")
    return res


def plot_exploration(res: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = (("train_success", "training success"), ("train_collisions", "training episodes that collided"),
              ("train_violations", "training episodes ended as violations"),
              ("eval_success", "evaluation success, final weights"))
    fig, axes = plt.subplots(1, len(panels), figsize=(18, 3.8), dpi=110)
    # Markers of falling size, so that methods with equal figures (the baseline and HAP
    # constraints often are) still show one above the other.
    styles = [dict(marker="o", ms=10, ls="-"), dict(marker="s", ms=7, ls="--"), dict(marker="^", ms=4, ls=":")]
    for ax, (key, title) in zip(axes, panels):
        for i, method in enumerate(res["methods"]):
            xs, mean, lo, hi = [], [], [], []
            for sigma in res["scales"]:
                v = [r[key] for r in res["runs"] if r["method"] == method and r["sigma"] == sigma]
                if v:
                    xs.append(sigma), mean.append(np.mean(v)), lo.append(min(v)), hi.append(max(v))
            ax.plot(xs, mean, color=f"C{i + 1}", label=COLUMN_NAMES[method], **styles[i % len(styles)])
            ax.fill_between(xs, lo, hi, color=f"C{i + 1}", alpha=0.15, lw=0)
        ax.set_xscale("log"), ax.set_xticks(res["scales"], [f"{s:g}" for s in res["scales"]])
        ax.set_xlabel("exploration scale: the actor's std (0.1 = default)"), ax.set_title(title, fontsize=10)
        ax.set_ylim(-0.02, 1.02), ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{res['task']}: {res['episodes']} training episodes per run, {res['seeds']} seed(s); "
                 f"evaluation on {res['eval_episodes']} held-out ICs", fontsize=9)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", bbox_inches="tight")
    plt.close(fig)
