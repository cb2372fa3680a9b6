"""Table I and Fig. 4 drawn from a table1.json (`cbl experiment table1`, cbl/experiments/table1.py):
the markdown table beside the paper's figures, the reference row, the final weights, the
noisy evaluation, the training collisions and the episodes to 70% training success, and
the learning curves.

The 95% interval of a cell is a bootstrap over the held-out ICs: the ICs are drawn again
with replacement (the same draw for every seed of the cell), and the cell's mean over seeds
taken each time. It says how much the figure owes to which ICs were drawn; the minimum over
seeds says how much it owes to the training seed.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from cbl_core.atomic import atomic_path
from cbl_core.names import LEARNING, TABLE1_METHODS

# Table I of the paper (simulation, 20 ICs each). Plain SAC is not in it: the paper says
# it "cannot produce any meaningful trajectory" (section V-D).
PAPER = {
    "CBL-DrawerPull-v0": {"gmm": 0.40, "sac-gmm": 0.60, "sac-gmm-baseline-poses": 1.00, "sac-gmm-hap": 1.00},
    "CBL-CubePushSimple-v0": {"gmm": 0.60, "sac-gmm": 0.70, "sac-gmm-baseline-poses": 0.75, "sac-gmm-hap": 0.95},
    "CBL-CubePushDifficult-v0": {"gmm": 0.50, "sac-gmm": 0.40, "sac-gmm-baseline-poses": 0.55, "sac-gmm-hap": 0.75},
}
ROW_NAMES = {"CBL-DrawerPull-v0": "Drawer pulling", "CBL-CubePushSimple-v0": "Cube pushing (simple)",
             "CBL-CubePushDifficult-v0": "Cube pushing (difficult)",
             "CBL-CubePushShelf-v0": "Cube pushing under a shelf (not in the paper)"}
COLUMN_NAMES = {"gmm": "GMM", "sac-gmm": "SAC-GMM", "sac-gmm-baseline-poses": "SAC-GMM with baseline poses",
                "sac-gmm-hap": "SAC-GMM-HAP", "sac-gmm-hap-clearance": "SAC-GMM-HAP + tool clearance (ours)",
                "sac": "plain SAC"}
# Under the paper's settings the two constrained methods of the paper check its constraint.
PAPER_COLUMN_NAMES = {**COLUMN_NAMES, "sac-gmm-baseline-poses": "SAC-GMM + baseline poses (paper's constraint)",
                      "sac-gmm-hap": "SAC-GMM-HAP (paper's constraint)"}
SETTINGS_TITLES = {
    "project": "this project's settings (narrow exploration; both constraints check the tool's clearance, "
               "in training and at evaluation)",
    "paper": "the paper's settings (Δθ up to 15 cm and 0.8 rad, no action cost, no mean pull; the paper's "
             "constraint, the nearest grid pose in the pose set, in training only; no constraint at evaluation)"}
TRAINING_TARGET = 0.7  # training success that "episodes to" counts up to (the Fig. 4 gain)
BOOTSTRAP_DRAWS = 2000


def column_names(res: dict) -> dict:
    return PAPER_COLUMN_NAMES if settings_name(res) == "paper" else COLUMN_NAMES


def settings_name(res: dict) -> str:
    return (res.get("settings") or {}).get("name", "project")


def _methods(res: dict) -> tuple:
    return TABLE1_METHODS[settings_name(res)]


def _learning(res: dict) -> list:
    """The table's learning methods, plain SAC last (as in the main table)."""
    return sorted((m for m in _methods(res) if m in LEARNING), key=lambda m: m == "sac")


def _pct(x) -> str:
    return "—" if x is None else f"{100 * x:.0f}%"


def _budget(res: dict, row: dict):
    """A row's training episodes per run, from its records (rows built apart may differ)."""
    runs = [r for c in _learning(res) for r in row["methods"][c]["runs"]]
    return max((r.get("budget_episodes") or r.get("episodes", 0) for r in runs), default=None)


def _commits(res: dict) -> str:
    found = sorted({r.get("git_commit") or "unknown" for row in res["tasks"].values()
                    for m in row["methods"].values() for r in m["runs"]})
    return ", ".join(f"`{c}`" for c in found)


def _validation_commits(res: dict) -> str:
    """Commits that validated the final weights of runs trained before that step existed
    (it runs after the learner stops, so it is the same step run later), if any."""
    found = sorted({r["final_validation_commit"] for row in res["tasks"].values()
                    for m in row["methods"].values() for r in m["runs"] if r.get("final_validation_commit")})
    return (" Final weights of runs trained before `cbl.run.launcher.validate_final` validated at " +
            ", ".join(f"`{c}`" for c in found) + ".") if found else ""


def bootstrap_interval(runs: list, key: str = "success_by_ic", draws: int = BOOTSTRAP_DRAWS,
                       seed: int = 0) -> tuple | None:
    """(low, high): the 95% bootstrap interval of the mean over seeds of per-IC outcomes
    (module docstring); None where the runs do not hold them on the same number of ICs."""
    outcomes = [r.get(key) for r in runs]
    if not outcomes or any(not o for o in outcomes) or len({len(o) for o in outcomes}) != 1:
        return None
    x = np.asarray(outcomes, float)  # (seeds, ICs)
    idx = np.random.default_rng(seed).integers(0, x.shape[1], (draws, x.shape[1]))
    means = x[:, idx].mean(axis=(0, 2))
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def episodes_to(curve: dict | None, target: float = TRAINING_TARGET) -> int | None:
    """The first logged episode count at which the run's training success reached `target`
    (None: never, or no curve)."""
    if not curve:
        return None
    for e, s in zip(curve.get("episodes", []), curve.get("success_rate", [])):
        if s is not None and s >= target:
            return int(e)
    return None


def _mean_min_interval(values: list, runs: list, key: str) -> str:
    """"mean (min) [95% interval]" of per-seed `values`, the interval from the runs' per-IC `key`."""
    ci = bootstrap_interval(runs, key)
    return f"{_pct(np.mean(values))} ({_pct(np.min(values))})" + (f" [{_pct(ci[0])}, {_pct(ci[1])}]" if ci else "")


def _cell(m: dict) -> str:
    return _mean_min_interval([r["success"] for r in m["runs"]], m["runs"], "success_by_ic")


def _learning_table(res: dict, title: str, cell) -> list:
    cols, names = _learning(res), column_names(res)
    lines = ["", title, "", "| Task | " + " | ".join(names[c] for c in cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for t, row in res["tasks"].items():
        lines.append(f"| {ROW_NAMES[t]} | " + " | ".join(cell(row["methods"][c]["runs"]) for c in cols) + " |")
    return lines


def _final(runs: list) -> str:
    final = [r["success_final"] for r in runs]
    return f"{_pct(np.mean(final))} ({_pct(np.min(final))})"


def _noisy(runs: list) -> str:
    noisy = [r["success_noisy"] for r in runs if r.get("success_noisy") is not None]
    return _mean_min_interval(noisy, runs, "noisy_by_ic") if len(noisy) == len(runs) else "—"


def training_rate(r: dict, key: str) -> float | None:
    """A run's training count `key` (train_<key> in its record) per training episode;
    None for a record from before the count existed. `tool_collisions` are the collisions
    in which no arm link touched."""
    if key == "tool_collisions":
        arm = training_rate(r, "arm_collisions")
        return None if arm is None else training_rate(r, "collisions") - arm
    n = r.get(f"train_{key}")
    return None if n is None else n / max(1, r["episodes"])


def _collisions(runs: list) -> str:
    rates = [training_rate(r, "collisions") for r in runs if "train_collisions" in r]
    if not rates:
        return "—"
    cell = f"{_pct(np.mean(rates))} ({_pct(np.max(rates))})"
    arm = [training_rate(r, "arm_collisions") for r in runs]
    if all(a is not None for a in arm):
        tool = [training_rate(r, "tool_collisions") for r in runs]
        cell += f": tool {_pct(np.mean(tool))}, arm {_pct(np.mean(arm))}"
    return cell


def _switches(runs: list) -> str:
    per = [training_rate(r, "branch_switches") for r in runs]
    if not per or any(p is None for p in per):
        return "—"
    return f"{np.mean(per):.2f} ({np.max(per):.2f})"


def _to_target(runs: list) -> str:
    found = [episodes_to(r.get("curve")) for r in runs]
    reached = [e for e in found if e is not None]
    if not reached:
        return f"never (0 of {len(runs)})"
    return f"{int(np.median(reached))} ({len(reached)} of {len(runs)})"


def _execution_line(tasks: list) -> str:
    """How the methods execute the poses they predict, and where HAP is held to its branch."""
    from actors.skill_episode import default_config

    held = [ROW_NAMES.get(t, t) for t in tasks if default_config(t).hap_branch]
    on_roadmap = [ROW_NAMES.get(t, t) for t in tasks if default_config(t).execution == "roadmap"]
    line = ("Execution: every method tracks each predicted pose with the IK solution nearest the arm's "
            "configuration (nearest-IK tracking, `EpisodeConfig.execution` \"nearest-ik\")")
    line += (f", except HAP's methods on {', '.join(on_roadmap)}, which take the roadmap's IK branch "
             "(\"roadmap\")." if on_roadmap else ".")
    if held:
        line += (f" On {', '.join(held)} both HAP methods also refuse a pose tracked outside the roadmap's IK "
                 "branch (`EpisodeConfig.hap_branch`, docs/hap.md).")
    return line


def table_markdown(res: dict) -> str:
    s, names = res["settings"], column_names(res)
    seeds = f"{s['seeds']} training seed" + ("s" if s["seeds"] > 1 else "")
    lines = [f"# Table I: success rates in simulation, {SETTINGS_TITLES[settings_name(res)]}", "",
             f"Ours: mean (min) [95% bootstrap interval over the ICs] over {seeds}, best validated weights "
             f"(what `cbl eval` uses), on the same {s['eval_episodes']} held-out ICs (eval seed "
             f"{res['eval_seed']}); the paper's figure after the slash (20 ICs). Runs at commit {_commits(res)}; "
             f"table at `{res['git_commit'] or 'unknown'}`.{_validation_commits(res)}", ""]
    cols = [c for c in _methods(res) if c != "sac"] + ["sac"]
    lines.append("| Task | training episodes per run | " + " | ".join(names[c] for c in cols) + " |")
    lines.append("|---" * (len(cols) + 2) + "|")
    for t, row in res["tasks"].items():
        cells = []
        for c in cols:
            m = row["methods"][c]
            ours = _pct(m["mean"]) if c == "gmm" else _cell(m)
            cells.append(f"{ours} / {_pct(PAPER.get(t, {}).get(c))}")
        lines.append(f"| {ROW_NAMES[t]} | {_budget(res, row)} | " + " | ".join(cells) + " |")
    tasks = list(res["tasks"])
    lines += ["", "Each cell: ours / the paper's. Plain SAC is not in the paper's table (it \"cannot "
              "produce any meaningful trajectory\", section V-D).", "", _execution_line(list(res["tasks"])), "",
              "The reference row: the hand-written refinement is not learned; it shows what the "
              "delta-theta space holds, on the same held-out ICs.", "",
              "| Reference | " + " | ".join(ROW_NAMES[t] for t in tasks) + " |", "|---" * (len(tasks) + 1) + "|",
              "| hand-written refinement (not learned) | "
              + " | ".join(_pct(res["tasks"][t]["hand_written"]) for t in tasks) + " |"]
    lines += _learning_table(res, "The same runs' final weights (learning, not selection): mean (min) over seeds.",
                             _final)
    lines += _learning_table(res, "The best validated weights with 5 mm of observation noise on x_o and x_g: "
                             "mean (min) [95% interval] over seeds.", _noisy)
    lines += _learning_table(res, "Training episodes that ended in a collision (a violation ends a constrained "
                             "episode before it): mean (max) over seeds; then the mean split into those where "
                             "only the tool touched and those where an arm link did.", _collisions)
    lines += _learning_table(res, "IK branch switches per training episode (joint targets on another closed-form "
                             "IK branch than the one before): mean (max) over seeds.", _switches)
    lines += _learning_table(res, f"Training episodes until the moving training success first reached "
                             f"{TRAINING_TARGET:.0%}: median over the seeds that reached it.", _to_target)
    return "\n".join(lines) + "\n"


def _training_bars(axes, res: dict, task: str) -> None:
    """Fig. 4's lower panels for one task: per learning method, the training episodes that
    collided (tool only, stacked under an arm link), the IK branch switches per episode,
    and the episodes to TRAINING_TARGET training success (a cross: a seed that never got there)."""
    cols, names = _learning(res), column_names(res)
    x = np.arange(len(cols))
    runs = [res["tasks"][task]["methods"][c]["runs"] for c in cols]

    def mean_of(rs, key):
        v = [training_rate(r, key) for r in rs]
        return float(np.mean(v)) if v and all(a is not None for a in v) else np.nan

    cx, sx, ex = axes
    tool, arm = (np.array([mean_of(rs, k) for rs in runs]) for k in ("tool_collisions", "arm_collisions"))
    cx.bar(x, np.nan_to_num(tool), color="C1", label="tool only")
    cx.bar(x, np.nan_to_num(arm), bottom=np.nan_to_num(tool), color="C3", label="an arm link")
    cx.set_ylabel("training collisions"), cx.legend(fontsize=7), cx.set_ylim(bottom=0)
    sx.bar(x, np.nan_to_num([mean_of(rs, "branch_switches") for rs in runs]), color="C4")
    sx.set_ylabel("branch switches / episode"), sx.set_ylim(bottom=0)
    budget = max((r.get("budget_episodes", 0) for rs in runs for r in rs), default=0)
    for i, rs in enumerate(runs):
        found = [episodes_to(r.get("curve")) for r in rs]
        reached = [e for e in found if e is not None]
        if reached:
            ex.bar(i, np.median(reached), color="C2")
            ex.plot([i] * len(reached), reached, "k.", ms=4)
        ex.plot([i] * (len(found) - len(reached)), [budget] * (len(found) - len(reached)), "rx", ms=6)
    ex.set_ylabel(f"episodes to {TRAINING_TARGET:.0%}")
    for ax in axes:
        ax.set_xticks(x, [names[c] if ax is ex else "" for c in cols], rotation=25, ha="right", fontsize=6)
        ax.grid(alpha=0.3, axis="y")


def plot_fig4(res: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks, names = list(res["tasks"]), column_names(res)
    fig, axes = plt.subplots(4, len(tasks), figsize=(5.2 * len(tasks), 3.9 + 3 * 2.6), dpi=110, squeeze=False,
                             gridspec_kw={"height_ratios": [3.9, 2.6, 2.6, 2.6]})
    for j, t in enumerate(tasks):
        _training_bars(axes[1:, j], res, t)
    for ax, t in zip(axes[0], tasks):
        for i, method in enumerate(_learning(res)):
            curves, key = [], "validation_success"
            records = res["tasks"][t]["methods"][method]["runs"]
            if not any(v is not None for r in records for v in r["curve"]["validation_success"]):
                key = "success_rate"  # a run too short to validate (--quick): training success
            for r in records:
                c = r["curve"]
                pts = [(e, v) for e, v in zip(c["episodes"], c[key]) if v is not None]
                if key == "validation_success" and r.get("final_validation"):  # the final weights'
                    pts.append((r["episodes"], r["final_validation"]["success"]))
                if pts:
                    curves.append(tuple(map(list, zip(*pts))))
            if not curves:
                continue
            grid = np.linspace(0, max(c[0][-1] for c in curves), 50)
            ys = np.array([np.interp(grid, e, v) for e, v in curves])
            ax.plot(grid, ys.mean(0), color=f"C{i}", ls="-" if key == "validation_success" else ":",
                    label=names[method] + ("" if key == "validation_success" else " (training success)"))
            ax.fill_between(grid, ys.min(0), ys.max(0), color=f"C{i}", alpha=0.18, lw=0)
        gmm = res["tasks"][t]["methods"]["gmm"]["mean"]
        ax.axhline(gmm, color="grey", ls="--", lw=1, label="GMM")
        ax.set_title(ROW_NAMES[t]), ax.set_xlabel("training episodes"), ax.set_ylabel("success")
        ax.set_ylim(-0.02, 1.02), ax.grid(alpha=0.3), ax.legend(fontsize=7, loc="lower right")
    fig.suptitle(f"Fig. 4, {settings_name(res)} settings: success over training episodes (deterministic policy "
                 "on validation ICs; band: worst to best seed);\nbelow, per method over its seeds: training "
                 f"collisions by part, IK branch switches, episodes to {TRAINING_TARGET:.0%} training success",
                 fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", bbox_inches="tight")
    plt.close(fig)
