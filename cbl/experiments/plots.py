"""One picture of several training runs: per task, validation success of the deterministic
policy (dots) and training success of the stochastic one (lines), one colour per seed.

    python -m cbl.experiments.plots OUT.png RUN_DIR [RUN_DIR ...]

Each RUN_DIR is a training run (its metrics.csv and summary.json).
"""
from __future__ import annotations

import json
import sys
from collections import defaultdict
from pathlib import Path


def plot_runs(run_dirs, out_file) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cbl_core.atomic import atomic_path
    from learner.metrics import read_metrics

    by_task = defaultdict(list)
    for d in map(Path, run_dirs):
        summary = json.loads((d / "summary.json").read_text())
        rows = read_metrics(d)
        by_task[summary["task"]].append((summary, rows))
    fig, axes = plt.subplots(1, len(by_task), figsize=(5 * len(by_task), 3.8), dpi=110, squeeze=False)
    for ax, (task, runs) in zip(axes[0], sorted(by_task.items())):
        for i, (summary, rows) in enumerate(sorted(runs, key=lambda r: r[0]["seed"])):
            colour = f"C{i}"
            ep = [r["episodes"] for r in rows]
            ax.plot(ep, [r["success_rate"] for r in rows], color=colour, alpha=0.45, lw=1)
            val = [(r["episodes"], r["validation_success"]) for r in rows if r["validation_success"] is not None]
            if val:
                ax.plot(*zip(*val), "o-", color=colour, ms=3, lw=1.5,
                        label=f"seed {summary['seed']}: validation ({summary['seconds']:.0f} s)")
        ax.set_title(f"{runs[0][0]['method']} on {task}", fontsize=9)
        ax.set_xlabel("training episodes"), ax.set_ylabel("success")
        ax.set_ylim(-0.02, 1.02), ax.grid(alpha=0.3), ax.legend(fontsize=7, loc="lower right")
    fig.suptitle("dots: deterministic policy on 20 validation ICs; lines: training success (moving 50)",
                 fontsize=9)
    with atomic_path(Path(out_file)) as tmp:
        fig.savefig(tmp, format="png", bbox_inches="tight")
    plt.close(fig)


if __name__ == "__main__":
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    plot_runs(sys.argv[2:], sys.argv[1])
