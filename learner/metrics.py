"""What a training run writes as it goes, for both transports: `metrics.csv` (one row per
report), TensorBoard event files where `tensorboard` is installed (`pip install
.[tensorboard]`; then `tensorboard --logdir RUN_DIR`), and `learning_curve.png` at the end.

Rates are over the last `WINDOW` episodes of all actors, from running totals
(`EpisodeWindow`). `validation_success` is the success of the deterministic policy on the
validation ICs, in the row after a validation result arrived (empty otherwise).
"""
from __future__ import annotations

import csv
import math
from collections import deque
from pathlib import Path

WINDOW = 50  # episodes behind the moving rates
METRICS = ["time", "episodes", "transitions", "updates", "weights_version", "success_rate", "collision_rate",
           "arm_collision_rate", "violation_rate", "branch_switches_per_episode", "alpha", "validation_success", "policy_lag_mean", "rejected_messages",
           "actor_restarts"]
# rate -> the running count it comes from (per episode, so switches are a mean count)
RATES = {"success_rate": "successes", "collision_rate": "collisions", "arm_collision_rate": "arm_collisions",
         "violation_rate": "violations", "branch_switches_per_episode": "branch_switches"}


class EpisodeWindow:
    """Rates over the last `n` episodes or more, from running totals: the difference to the
    newest mark at least `n` episodes back (the start, until there is one)."""

    def __init__(self, n: int):
        self.n, self.marks = n, deque([(0, {})])

    def rates(self, episodes: int, counts: dict) -> dict:
        self.marks.append((episodes, dict(counts)))
        while len(self.marks) > 1 and self.marks[1][0] <= episodes - self.n:
            self.marks.popleft()
        e0, c0 = self.marks[0]
        span = episodes - e0
        return {k: (v - c0.get(k, 0)) / span if span > 0 else 0.0 for k, v in counts.items()}


class MetricsLog:
    """metrics.csv (appended to on resume) and, where available, TensorBoard scalars."""

    def __init__(self, run_dir, resume: bool = False, tensorboard: bool = True):
        self.path = Path(run_dir) / "metrics.csv"
        new = not (resume and self.path.exists())
        # A resumed run appends under its file's own header (one written before a column
        # existed keeps its columns), so every row lines up with it.
        self.fields = METRICS if new else _header(self.path) or METRICS
        self._f = open(self.path, "w" if new else "a", newline="")
        self._w = csv.DictWriter(self._f, fieldnames=self.fields, extrasaction="ignore")
        if new:
            self._w.writeheader()
        self._tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
                self._tb = SummaryWriter(str(run_dir))
            except ImportError:  # tensorboard is an optional extra
                pass
        self.rows: list = []

    def write(self, row: dict) -> None:
        self._w.writerow({k: _cell(row.get(k)) for k in self.fields})
        self._f.flush()
        self.rows.append(row)
        if self._tb is not None:
            for k, v in row.items():
                if k not in ("time", "episodes") and isinstance(v, (int, float)) and math.isfinite(v):
                    self._tb.add_scalar(f"cbl/{k}", v, global_step=int(row["episodes"]))
            self._tb.flush()

    def close(self) -> None:
        self._f.close()
        if self._tb is not None:
            self._tb.close()


def _cell(v):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return ""
    return round(v, 4) if isinstance(v, float) else v


def _header(path: Path) -> list | None:
    with open(path, newline="") as f:
        return next(csv.reader(f), None)


def read_metrics(run_dir) -> list:
    """The rows of RUN_DIR/metrics.csv with numbers as floats (None where empty)."""
    with open(Path(run_dir) / "metrics.csv", newline="") as f:
        return [{k: (float(v) if v not in ("", None) else None) for k, v in r.items()} for r in csv.DictReader(f)]


def plot_learning_curve(run_dir, title: str) -> None:
    """RUN_DIR/learning_curve.png: training success, collisions and violations (moving
    WINDOW episodes) and the deterministic policy's validation success, against episodes."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cbl_core.atomic import atomic_path

    rows = read_metrics(run_dir)
    if not rows:
        return
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4), dpi=110, gridspec_kw={"width_ratios": [3, 2]})
    ep = [r["episodes"] for r in rows]
    ax.plot(ep, [r["success_rate"] for r in rows], label=f"success (moving {WINDOW} episodes)")
    ax.plot(ep, [r["collision_rate"] for r in rows], label="collision", alpha=0.7)
    if rows[0].get("arm_collision_rate") is not None:
        ax.plot(ep, [r["arm_collision_rate"] for r in rows], label="... of an arm link", alpha=0.7, ls="--")
    ax.plot(ep, [r["violation_rate"] for r in rows], label="constraint violation", alpha=0.7)
    val = [(r["episodes"], r["validation_success"]) for r in rows if r["validation_success"] is not None]
    if val:
        ax.plot(*zip(*val), "o-", label="validation success (deterministic)", ms=3)
    ax.set_xlabel("training episodes (all actors)"), ax.set_ylabel("rate"), ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3), ax.legend(loc="upper left", fontsize=8)
    t = [r["time"] for r in rows]
    bx.plot(t, [r["updates"] for r in rows], label="SAC updates")
    bx.plot(t, [r["transitions"] for r in rows], label="transitions")
    bx.set_xlabel("seconds"), bx.grid(alpha=0.3), bx.legend(fontsize=8)
    fig.suptitle(title)
    with atomic_path(Path(run_dir) / "learning_curve.png") as tmp:
        fig.savefig(tmp, format="png", bbox_inches="tight")
    plt.close(fig)
