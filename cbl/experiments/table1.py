"""`cbl experiment table1`: the paper's Table I and Fig. 4 from one command.

Every method of Table I on every task (or one, `--task`), under one of the settings of
`cbl_core.names.SETTINGS` (`--settings`: this project's, or the paper's wide exploration
with the paper's constraint, which adds this project's HAP with tool clearance as a column
of its own), each learning method trained through the distributed system
(`launcher.train_distributed`: a learner and actors over Zenoh on loopback) for the same
episode budget, with `seeds` training seeds. Each run is
evaluated on the same `eval_episodes` ICs of `eval_seed`, a stream no training,
validation or demonstration uses (`cbl_core.names.eval_ic_seed`), with its best validated
weights (as `cbl eval`) and its final ones, and the best again with EVAL_NOISE of
observation noise. The GMM is evaluated once: it has nothing to
seed. Beside them: the hand-written refinement (`actors/reference_refinement.py`), the
reference row, not learned.

Resumable: each finished run leaves DIR/runs/<task>/<method>/seed-<s>/eval.json and is
skipped next time; an unfinished one is started again from scratch. A task not asked for
this time stays in the table where all its runs finished before, or where DIR/table1.json
already holds its row (so one task can be rerun, at its own budget, into a table whose
other rows were built elsewhere). DIR gets
- table1.md: the paper's layout, our mean (min) over seeds beside the paper's figure
  (cbl/experiments/table1_report.py);
- table1.json: every number, seed, budget, wall time, per-IC outcome, learning curve and
  the git commit;
- policies/<task>-<method>.pt: the policy of each row's median seed (`policy_seed`);
- fig4.png: validation success against training episodes, a panel per task, a line per
  method (mean over seeds, the band from the worst to the best seed).
"""
from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np

from actors.envs import check_task
from cbl_core.atomic import atomic_path, atomic_write_text
from cbl_core.errors import CBLError
from cbl_core.names import LEARNING, SETTINGS, TABLE1_METHODS, TASK_IDS

from cbl.experiments.provenance import git_commit
from cbl.experiments.table1_report import COLUMN_NAMES, PAPER, ROW_NAMES, plot_fig4, table_markdown  # noqa: F401  (re-exported)

FULL = {"seeds": 3, "episodes": 1000, "eval_episodes": 50, "validation": None}  # None: the launcher's VALIDATION
QUICK = {"seeds": 1, "episodes": 4, "eval_episodes": 2, "validation": {"every": 2, "episodes": 2}}
EVAL_NOISE = 0.005  # m on x_o and x_g: the training noise (paper section IV-A), at evaluation


def _run_one(task: str, method: str, seed: int, run_dir: Path, settings: dict, eval_seed: int,
             actors: int, progress: bool) -> dict:
    """Train (learning methods) and evaluate one run; its eval.json marks it finished."""
    from actors.evaluation import evaluate

    from cbl.run.launcher import train_distributed
    from cbl_core.run_config import RunConfig

    done = run_dir / "eval.json"
    record = finished_run(run_dir, settings["episodes"], settings["eval_episodes"], settings["name"])
    if record is not None:
        return {**_training_counts(run_dir), **record}
    if run_dir.exists():
        shutil.rmtree(run_dir)  # an unfinished run of ours: start it again
    run_dir.mkdir(parents=True)
    t0 = time.perf_counter()
    summary = {}
    if method in LEARNING:
        config = RunConfig(task=task, method=method, run_dir=str(run_dir), seed=seed, settings=settings["name"],
                           actors=actors, budget_episodes=settings["episodes"]).checked()
        summary = train_distributed(config, progress=progress, validation=settings["validation"])
    train_s = time.perf_counter() - t0
    ckpt = run_dir / "policy.pt" if method in LEARNING else None
    best = evaluate(task, method, ckpt, settings["eval_episodes"], eval_seed)
    final = evaluate(task, method, ckpt, settings["eval_episodes"], eval_seed, which="final") if ckpt else best
    noisy = evaluate(task, method, ckpt, settings["eval_episodes"], eval_seed, obs_noise=EVAL_NOISE)
    record = {"task": task, "method": method, "seed": seed, "settings": settings["name"],
              "success": best["success_rate"], "success_final": final["success_rate"],
              "success_noisy": noisy["success_rate"], "noisy_by_ic": noisy["success_by_ic"],
              "collision_rate": best["collision_rate"],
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
    out = {f"train_{k}": summary[k] for k in ("successes", "collisions", "arm_collisions", "violations",
                                               "branch_switches") if k in summary}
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


def finished_run(run_dir: Path, episodes: int, eval_episodes: int, settings: str = "project") -> dict | None:
    """RUN_DIR/eval.json where the run finished (None: none, or a damaged one to run again);
    a run of another budget or other settings is refused, so one table never mixes two."""
    record = _finished(Path(run_dir) / "eval.json")
    if record is not None:
        budget = (record.get("budget_episodes"), record.get("eval_episodes"))
        if budget != (episodes, eval_episodes):
            raise CBLError(f"{run_dir} was run with {budget[0]} episodes and {budget[1]} held-out ICs, not "
                           f"{episodes} and {eval_episodes}: use another --out")
        if record.get("settings", "project") != settings:
            raise CBLError(f"{run_dir} was run with the {record.get('settings', 'project')} settings, not "
                           f"{settings}: use another --out")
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
    for method in TABLE1_METHODS[settings["name"]]:
        runs = []
        for seed in _seeds(method, settings):
            say(f"[table1] {task} {method} seed {seed} ...", flush=True)
            run_dir = out_dir / "runs" / task / method / f"seed-{seed}"
            runs.append(_run_one(task, method, seed, run_dir, settings, eval_seed, actors, progress))
        rows[method] = _summary(runs)
        if method in LEARNING:
            src = out_dir / "runs" / task / method / f"seed-{rows[method]['policy_seed']}" / "policy.pt"
            if src.is_file():
                _publish_policy(src, out_dir / "policies" / f"{task}-{method}.pt", task, method)
            else:  # a run finished in an earlier sitting whose record, not checkpoint, was kept
                say(f"[table1] {task} {method}: the median seed's checkpoint {src} is not here; "
                    "its policy is not published", flush=True)
    ref_file = out_dir / "runs" / task / "hand-written.json"
    ref = _finished(ref_file)
    if ref is None:
        ref = evaluate_reference(task, settings["eval_episodes"], eval_seed, settings=settings["name"])
        atomic_write_text(ref_file, json.dumps(ref, indent=1))
    return {"methods": rows, "hand_written": ref["success_rate"]}


def _publish_policy(src: Path, dst: Path, task: str, method: str) -> None:
    """The run's checkpoint without its replay buffer (only a resume needs it): what
    `cbl eval` and `cbl refine` load, a quarter of the size or less."""
    from cbl_core.checkpoint import load_checkpoint, save_checkpoint

    data = load_checkpoint(src, task=task, method=method)
    data.pop("replay", None)
    dst.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(dst, data)


def _finished_row(task: str, settings: dict, out_dir: Path) -> dict | None:
    """The row of a task whose every run (and the reference) finished earlier, else None."""
    rows = {}
    for method in TABLE1_METHODS[settings["name"]]:
        dirs = [out_dir / "runs" / task / method / f"seed-{s}" for s in _seeds(method, settings)]
        runs = [_finished(d / "eval.json") for d in dirs]
        if None in runs:
            return None
        rows[method] = _summary([{**_training_counts(d), **r} for d, r in zip(dirs, runs)])
    ref = _finished(out_dir / "runs" / task / "hand-written.json")
    return None if ref is None else {"methods": rows, "hand_written": ref["success_rate"]}


def _table_rows(path: Path, settings: str) -> dict:
    """The rows of an earlier table1.json ({} where there is none); a damaged one is an error,
    since writing the new table would lose its rows, and so is one of other settings."""
    if not path.exists():
        return {}
    try:
        res = json.loads(path.read_text())
        tasks, found = res["tasks"], (res.get("settings") or {}).get("name", "project")
        if tasks and found != settings:
            raise CBLError(f"{path} holds a table of the {found} settings, not {settings}: use another --out")
        if not isinstance(tasks, dict) or not all(t in TASK_IDS and set(TABLE1_METHODS[settings]) <= set(r["methods"])
                                                  and "hand_written" in r for t, r in tasks.items()):
            raise ValueError("not a table1.json")
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        raise CBLError(f"{path} is damaged ({e.__class__.__name__}): move it away, or use another --out") from None
    return tasks


def table1(out_dir, task: str | None = None, quick: bool = False, seeds: int | None = None,
           episodes: int | None = None, eval_episodes: int | None = None, eval_seed: int = 99,
           actors: int = 2, progress: bool = True, settings_name: str = "project") -> dict:
    chosen = [check_task(task)] if task else list(TASK_IDS)
    if settings_name not in SETTINGS:
        raise CBLError(f"--settings must be one of {', '.join(SETTINGS)}, got {settings_name!r}")
    settings = dict(QUICK if quick else FULL, name=settings_name)
    for name, v in (("seeds", seeds), ("episodes", episodes), ("eval_episodes", eval_episodes)):
        if v is not None:
            if v < 1:
                raise CBLError(f"--{name.replace('_', '-')} must be at least 1, got {v}")
            settings[name] = v
    out_dir = Path(out_dir)
    res = {"tasks": {}, "settings": settings, "eval_seed": eval_seed, "actors": actors, "quick": quick,
           "git_commit": git_commit(), "paper": PAPER}
    earlier = _table_rows(out_dir / "table1.json", settings_name)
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
