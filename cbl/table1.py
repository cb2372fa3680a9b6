"""`cbl experiment table1`: the paper's Table I and Fig. 4 from one command.

Every method of Table I on every task (or one, `--task`), each learning method trained
through the distributed system (`launcher.train_distributed`: a learner and actors over
Zenoh on loopback) for the same episode budget, with `seeds` training seeds. Each run is
evaluated on the same `eval_episodes` ICs of `eval_seed`, a stream no training,
validation or demonstration uses (`cbl_core.names.eval_ic_seed`), with its best validated
weights (as `cbl eval`) and its final ones. The GMM is evaluated once: it has nothing to
seed. Beside them: the hand-written refinement (`actors/reference_refinement.py`), the
reference row, not learned.

Resumable: each finished run leaves DIR/runs/<task>/<method>/seed-<s>/eval.json and is
skipped next time; an unfinished one is started again from scratch. A task not asked for
this time stays in the table where all its runs finished before, or where DIR/table1.json
already holds its row (so one task can be rerun, at its own budget, into a table whose
other rows were built elsewhere). DIR gets
- table1.md: the paper's layout, our mean (min) over seeds beside the paper's figure;
- table1.json: every number, seed, budget, wall time, per-IC outcome, learning curve and
  the git commit;
- policies/<task>-<method>.pt: the policy of each row's median seed (`policy_seed`);
- fig4.png: validation success against training episodes, a panel per task, a line per
  method (mean over seeds, the band from the worst to the best seed).
"""
from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np

from actors.envs import check_task
from cbl_core.atomic import atomic_path, atomic_write_text
from cbl_core.errors import CBLError
from cbl_core.names import LEARNING, METHODS, TASK_IDS

# Table I of the paper (simulation, 20 ICs each). Plain SAC is not in it: the paper says
# it "cannot produce any meaningful trajectory" (section V-D).
PAPER = {
    "CBL-DrawerPull-v0": {"gmm": 0.40, "sac-gmm": 0.60, "sac-gmm-baseline-poses": 1.00, "sac-gmm-hap": 1.00},
    "CBL-CubePushSimple-v0": {"gmm": 0.60, "sac-gmm": 0.70, "sac-gmm-baseline-poses": 0.75, "sac-gmm-hap": 0.95},
    "CBL-CubePushDifficult-v0": {"gmm": 0.50, "sac-gmm": 0.40, "sac-gmm-baseline-poses": 0.55, "sac-gmm-hap": 0.75},
}
ROW_NAMES = {"CBL-DrawerPull-v0": "Drawer pulling", "CBL-CubePushSimple-v0": "Cube pushing (simple)",
             "CBL-CubePushDifficult-v0": "Cube pushing (difficult)"}
COLUMN_NAMES = {"gmm": "GMM", "sac-gmm": "SAC-GMM", "sac-gmm-baseline-poses": "SAC-GMM with baseline poses",
                "sac-gmm-hap": "SAC-GMM-HAP", "sac": "plain SAC"}
FULL = {"seeds": 3, "episodes": 1000, "eval_episodes": 50, "validation": {"every": 50, "episodes": 20}}
QUICK = {"seeds": 1, "episodes": 4, "eval_episodes": 2, "validation": {"every": 2, "episodes": 2}}


def git_commit() -> str | None:
    """The commit of this code, with "-dirty" where tracked files differ from it."""
    here = Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10,
                              cwd=here).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, timeout=10, cwd=here).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return (head + ("-dirty" if dirty else "")) or None


def _run_one(task: str, method: str, seed: int, run_dir: Path, settings: dict, eval_seed: int,
             actors: int, progress: bool) -> dict:
    """Train (learning methods) and evaluate one run; its eval.json marks it finished."""
    from actors.evaluation import evaluate

    from .launcher import train_distributed

    done = run_dir / "eval.json"
    record = finished_run(run_dir, settings["episodes"], settings["eval_episodes"])
    if record is not None:
        return {**_training_counts(run_dir), **record}
    if run_dir.exists():
        shutil.rmtree(run_dir)  # an unfinished run of ours: start it again
    run_dir.mkdir(parents=True)
    t0 = time.perf_counter()
    summary = {}
    if method in LEARNING:
        summary = train_distributed(task, method, actors, run_dir, budget_episodes=settings["episodes"],
                                    seed=seed, progress=progress, validation=settings["validation"])
    train_s = time.perf_counter() - t0
    ckpt = run_dir / "policy.pt" if method in LEARNING else None
    best = evaluate(task, method, ckpt, settings["eval_episodes"], eval_seed)
    final = evaluate(task, method, ckpt, settings["eval_episodes"], eval_seed, which="final") if ckpt else best
    record = {"task": task, "method": method, "seed": seed, "success": best["success_rate"],
              "success_final": final["success_rate"], "collision_rate": best["collision_rate"],
              "violation_rate": best["violation_rate"], "train_seconds": round(train_s, 1),
              "episodes": summary.get("episodes", 0), "updates": summary.get("updates", 0),
              "budget_episodes": settings["episodes"], "eval_episodes": settings["eval_episodes"],
              "success_by_ic": best["success_by_ic"], "curve": _curve(run_dir) if ckpt else None,
              "final_validation": None, **_training_counts(run_dir),  # the summary's, if any
              "git_commit": git_commit(), "run_dir": str(run_dir)}
    atomic_write_text(done, json.dumps(record, indent=1))
    return record


def _training_counts(run_dir: Path) -> dict:
    """Successes, collisions and violations over the run's training episodes (its
    summary.json; none for the GMM): what the constraint changes while SAC explores. Also
    the final weights' validation, for records written before they held it."""
    summary = _finished(Path(run_dir) / "summary.json") or {}
    out = {f"train_{k}": summary[k] for k in ("successes", "collisions", "violations") if k in summary}
    if summary.get("final_validation") is not None:
        out["final_validation"] = summary["final_validation"]
    return out


def _curve(run_dir: Path) -> dict:
    """The run's training and validation success against episodes, kept in its record so
    that Fig. 4 can be drawn again from table1.json alone."""
    from learner.metrics import read_metrics

    rows = read_metrics(run_dir)
    return {"episodes": [r["episodes"] for r in rows], "success_rate": [r["success_rate"] for r in rows],
            "validation_success": [r["validation_success"] for r in rows]}


def _finished(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def finished_run(run_dir: Path, episodes: int, eval_episodes: int) -> dict | None:
    """RUN_DIR/eval.json where the run finished (None: none, or a damaged one to run again);
    a run of another budget is refused, so one table never mixes two budgets."""
    record = _finished(Path(run_dir) / "eval.json")
    if record is not None:
        budget = (record.get("budget_episodes"), record.get("eval_episodes"))
        if budget != (episodes, eval_episodes):
            raise CBLError(f"{run_dir} was run with {budget[0]} episodes and {budget[1]} held-out ICs, not "
                           f"{episodes} and {eval_episodes}: use another --out")
    return record


def _median_run(runs: list) -> dict:
    """The run whose held-out success is the median of its seeds (the lower one of two):
    the policy that represents the row, neither its best seed nor its worst."""
    order = sorted(runs, key=lambda r: (r["success"], r["seed"]))
    return order[(len(order) - 1) // 2]


def _summary(runs: list) -> dict:
    ok = [r["success"] for r in runs]
    return {"runs": runs, "mean": float(np.mean(ok)), "min": float(np.min(ok)),
            "mean_final": float(np.mean([r["success_final"] for r in runs])),
            "train_seconds": [r["train_seconds"] for r in runs], "policy_seed": _median_run(runs)["seed"]}


def _seeds(method: str, settings: dict) -> range:
    return range(settings["seeds"]) if method in LEARNING else range(1)


def _task_row(task: str, settings: dict, out_dir: Path, eval_seed: int, actors: int, progress: bool) -> dict:
    """Train and evaluate what is not finished of one task; copy each method's median-seed
    policy to OUT/policies/<task>-<method>.pt."""
    from actors.evaluation import evaluate_reference

    say = print if progress else (lambda *a, **k: None)
    rows = {}
    for method in METHODS:
        runs = []
        for seed in _seeds(method, settings):
            say(f"[table1] {task} {method} seed {seed} ...", flush=True)
            run_dir = out_dir / "runs" / task / method / f"seed-{seed}"
            runs.append(_run_one(task, method, seed, run_dir, settings, eval_seed, actors, progress))
        rows[method] = _summary(runs)
        if method in LEARNING:
            src = out_dir / "runs" / task / method / f"seed-{rows[method]['policy_seed']}" / "policy.pt"
            _publish_policy(src, out_dir / "policies" / f"{task}-{method}.pt", task, method)
    ref_file = out_dir / "runs" / task / "hand-written.json"
    ref = _finished(ref_file)
    if ref is None:
        ref = evaluate_reference(task, settings["eval_episodes"], eval_seed)
        atomic_write_text(ref_file, json.dumps(ref, indent=1))
    return {"methods": rows, "hand_written": ref["success_rate"]}


def _publish_policy(src: Path, dst: Path, task: str, method: str) -> None:
    """The run's checkpoint without its replay buffer (only a resume needs it): what
    `cbl eval` and `cbl refine` load, a quarter of the size or less."""
    from learner.checkpoint import load_checkpoint, save_checkpoint

    data = load_checkpoint(src, task=task, method=method)
    data.pop("replay", None)
    dst.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(dst, data)


def _finished_row(task: str, settings: dict, out_dir: Path) -> dict | None:
    """The row of a task whose every run (and the reference) finished earlier, else None."""
    rows = {}
    for method in METHODS:
        dirs = [out_dir / "runs" / task / method / f"seed-{s}" for s in _seeds(method, settings)]
        runs = [_finished(d / "eval.json") for d in dirs]
        if None in runs:
            return None
        rows[method] = _summary([{**_training_counts(d), **r} for d, r in zip(dirs, runs)])
    ref = _finished(out_dir / "runs" / task / "hand-written.json")
    return None if ref is None else {"methods": rows, "hand_written": ref["success_rate"]}


def _table_rows(path: Path) -> dict:
    """The rows of an earlier table1.json ({} where there is none); a damaged one is an error,
    since writing the new table would lose its rows."""
    if not path.exists():
        return {}
    try:
        tasks = json.loads(path.read_text())["tasks"]
        if not isinstance(tasks, dict) or not all(
                t in TASK_IDS and set(METHODS) <= set(r["methods"]) and "hand_written" in r for t, r in tasks.items()):
            raise ValueError("not a table1.json")
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise CBLError(f"{path} is damaged ({e.__class__.__name__}): move it away, or use another --out") from None
    return tasks


def table1(out_dir, task: str | None = None, quick: bool = False, seeds: int | None = None,
           episodes: int | None = None, eval_episodes: int | None = None, eval_seed: int = 99,
           actors: int = 2, progress: bool = True) -> dict:
    chosen = [check_task(task)] if task else list(TASK_IDS)
    settings = dict(QUICK if quick else FULL)
    for name, v in (("seeds", seeds), ("episodes", episodes), ("eval_episodes", eval_episodes)):
        if v is not None:
            if v < 1:
                raise CBLError(f"--{name.replace('_', '-')} must be at least 1, got {v}")
            settings[name] = v
    out_dir = Path(out_dir)
    res = {"tasks": {}, "settings": settings, "eval_seed": eval_seed, "actors": actors, "quick": quick,
           "git_commit": git_commit(), "paper": PAPER}
    earlier = _table_rows(out_dir / "table1.json")
    for t in TASK_IDS:
        row = (_task_row(t, settings, out_dir, eval_seed, actors, progress) if t in chosen
               else _finished_row(t, settings, out_dir) or earlier.get(t))  # a task not chosen joins where it is done
        if row is not None:
            res["tasks"][t] = row
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_dir / "table1.json", json.dumps(res, indent=1))
    atomic_write_text(out_dir / "table1.md", table_markdown(res))
    plot_fig4(res, out_dir / "fig4.png")
    return res


def _pct(x) -> str:
    return "—" if x is None else f"{100 * x:.0f}%"


def _budget(row: dict):
    """A row's training episodes per run, from its records (rows built apart may differ)."""
    runs = [r for c in LEARNING for r in row["methods"][c]["runs"]]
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
    return (" Final weights of runs trained before `cbl.launcher.validate_final` validated at " +
            ", ".join(f"`{c}`" for c in found) + ".") if found else ""


def table_markdown(res: dict) -> str:
    s = res["settings"]
    seeds = f"{s['seeds']} training seed" + ("s" if s["seeds"] > 1 else "")
    lines = ["# Table I: success rates in simulation", "",
             f"Ours: mean (min) over {seeds}, best validated weights (what `cbl eval` uses), on the "
             f"same {s['eval_episodes']} held-out ICs (eval seed {res['eval_seed']}); the paper's figure "
             f"after the slash (20 ICs). Runs at commit {_commits(res)}; table at "
             f"`{res['git_commit'] or 'unknown'}`.{_validation_commits(res)}", ""]
    cols = ["gmm", "sac-gmm", "sac-gmm-baseline-poses", "sac-gmm-hap", "sac"]
    head = " | ".join(COLUMN_NAMES[c] for c in cols)
    lines.append(f"| Task | training episodes per run | {head} |")
    lines.append("|---" * (len(cols) + 2) + "|")
    for t, row in res["tasks"].items():
        cells = []
        for c in cols:
            m = row["methods"][c]
            ours = _pct(m["mean"]) if c == "gmm" else f"{_pct(m['mean'])} ({_pct(m['min'])})"
            cells.append(f"{ours} / {_pct(PAPER[t].get(c))}")
        lines.append(f"| {ROW_NAMES[t]} | {_budget(row)} | " + " | ".join(cells) + " |")
    tasks = list(res["tasks"])
    lines += ["", "Each cell: ours / the paper's. Plain SAC is not in the paper's table (it \"cannot "
              "produce any meaningful trajectory\", section V-D).", "",
              "The reference row: the hand-written refinement is not learned; it shows what the "
              "delta-theta space holds, on the same held-out ICs.", "",
              "| Reference | " + " | ".join(ROW_NAMES[t] for t in tasks) + " |", "|---" * (len(tasks) + 1) + "|",
              "| hand-written refinement (not learned) | "
              + " | ".join(_pct(res["tasks"][t]["hand_written"]) for t in tasks) + " |", "",
              "The same runs' final weights (learning, not selection): mean (min) over seeds.", "",
              "| Task | " + " | ".join(COLUMN_NAMES[c] for c in LEARNING) + " |", "|---" * (len(LEARNING) + 1) + "|"]
    for t, row in res["tasks"].items():
        cells = []
        for c in LEARNING:
            final = [r["success_final"] for r in row["methods"][c]["runs"]]
            cells.append(f"{_pct(np.mean(final))} ({_pct(np.min(final))})")
        lines.append(f"| {ROW_NAMES[t]} | " + " | ".join(cells) + " |")
    lines += ["", "Training episodes that ended in a collision (a violation ends a constrained episode "
              "before it): mean (max) over seeds.", "",
              "| Task | " + " | ".join(COLUMN_NAMES[c] for c in LEARNING) + " |", "|---" * (len(LEARNING) + 1) + "|"]
    for t, row in res["tasks"].items():
        cells = []
        for c in LEARNING:
            rates = [r["train_collisions"] / max(1, r["episodes"]) for r in row["methods"][c]["runs"]
                     if "train_collisions" in r]
            cells.append(f"{_pct(np.mean(rates))} ({_pct(np.max(rates))})" if rates else "—")
        lines.append(f"| {ROW_NAMES[t]} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_fig4(res: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(res["tasks"])
    fig, axes = plt.subplots(1, len(tasks), figsize=(5.2 * len(tasks), 3.9), dpi=110, squeeze=False)
    for ax, t in zip(axes[0], tasks):
        for i, method in enumerate(LEARNING):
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
                    label=COLUMN_NAMES[method] + ("" if key == "validation_success" else " (training success)"))
            ax.fill_between(grid, ys.min(0), ys.max(0), color=f"C{i}", alpha=0.18, lw=0)
        gmm = res["tasks"][t]["methods"]["gmm"]["mean"]
        ax.axhline(gmm, color="grey", ls="--", lw=1, label="GMM")
        ax.set_title(ROW_NAMES[t]), ax.set_xlabel("training episodes"), ax.set_ylabel("success")
        ax.set_ylim(-0.02, 1.02), ax.grid(alpha=0.3), ax.legend(fontsize=7, loc="lower right")
    fig.suptitle("Fig. 4: success over training episodes (deterministic policy on validation ICs; "
                 "band: worst to best seed)", fontsize=9)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", bbox_inches="tight")
    plt.close(fig)
