"""`cbl experiment table2`: the paper's Table II analogue. Each method runs the hardware
bridge (bridge/run.py) on the twin with the Table II discrepancies
(bridge.twin.TABLE_II), on the same ICs; a method's finished report is kept and reused.

`--robot ursim` runs the same episodes through the genuine ur-rtde client against
`cbl ursim` (the twin's scene behind an emulated UR controller, in wall-clock time), beside
the lock-step twin's, on every task: the robot path with real timing."""
from __future__ import annotations

import json
from pathlib import Path

from cbl_core.atomic import atomic_write_text
from cbl_core.errors import CBLError

from bridge.run import IC_STREAM, METHODS, run_bridge
from cbl.experiments.provenance import git_commit
from cbl.ursim.process import EmulatorProcess

DEFAULT_METHODS = ("gmm", "sac-gmm", "sac-gmm-hap")
PAPER = {"gmm": "20%", "sac-gmm": "40%", "sac-gmm-hap": "70%"}  # the paper's Table II, real UR5


def _finished(done: Path, episodes: int, refine_episodes: int):
    """A finished report of this budget, or None; another budget is refused."""
    if not done.is_file():
        return None
    try:
        report = json.loads(done.read_text())
    except (OSError, ValueError):
        return None
    if report.get("refine_episodes") != refine_episodes or len(report.get("episodes", [])) != episodes:
        raise CBLError(f"{done} holds another budget; use another --out")
    return report


def _check_methods(methods) -> None:
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise CBLError(f"--methods: unknown {', '.join(bad) or '(none given)'}; known: {', '.join(METHODS)}")


def _twin_rows(out_dir: Path, task, methods, episodes, refine_episodes, progress) -> dict:
    rows = {}
    for method in methods:
        run_dir = out_dir / "table2" / task / method
        done = run_dir / "report.json"
        report = _finished(done, episodes, refine_episodes)
        if report is None:
            report = run_bridge(task, "twin", "twin", method, episodes=episodes, refine_episodes=refine_episodes,
                                seed=IC_STREAM, run_dir=run_dir, progress=progress)
            report["git_commit"] = git_commit()
            atomic_write_text(done, json.dumps(report, indent=2))
        rows[method] = report
    return rows


def table2(out_dir, task: str = "CBL-CubePushDifficult-v0", methods=DEFAULT_METHODS, episodes: int = 20,
           refine_episodes: int = 5, progress: bool = True) -> dict:
    out_dir = Path(out_dir)
    _check_methods(methods)
    rows = _twin_rows(out_dir, task, methods, episodes, refine_episodes, progress)
    result = {"task": task, "episodes": episodes, "refine_episodes": refine_episodes,
              "discrepancy": next(iter(rows.values()))["discrepancy"],
              "methods": {m: {**r["total"], "git_commit": r.get("git_commit"),
                              "success_by_ic": [e["success"] for e in r["episodes"]]} for m, r in rows.items()}}
    atomic_write_text(out_dir / "table2.json", json.dumps(result, indent=2))
    atomic_write_text(out_dir / "table2.md", _markdown(result))
    return result


def _markdown(res: dict) -> str:
    d = res["discrepancy"]
    lines = [f"# Table II analogue: {res['task']} through the twin, {res['episodes']} ICs", "",
             f"Discrepancies: base off by {d['base_offset']} m, cube off by {d['object_offset']} m, pixel noise "
             f"{d['marker_noise']} grey levels, friction x{d['friction_scale']}, mass x{d['mass_scale']}, "
             f"{d['latency_steps']} control period(s) of latency. Refinement: up to {res['refine_episodes']} "
             "episodes in the bridge's mirror per IC (none for the GMM).", "",
             "| method | success | collisions | refusals | watchdog stops | object error, xy (mm) | "
             "refinement s per batch | paper (real UR5) | commit |", "|---|---|---|---|---|---|---|---|---|"]
    for m, r in res["methods"].items():
        obj = r["perception_error"].get("object", {}).get("median_xy_mm")
        lines.append(f"| {m} | {r['success_rate']:.0%} | {r['collision_rate']:.0%} | {r['refusals']} | "
                     f"{r['watchdog_stops']} | {obj} | {r['refinement_seconds_per_batch']} | {PAPER.get(m, '')} | "
                     f"{r.get('git_commit') or ''} |")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------ through cbl ursim
def _cpu_ticks() -> list | None:
    """/proc/stat's machine-wide CPU ticks (user .. steal), or None off Linux."""
    try:
        with open("/proc/stat") as f:
            return [int(x) for x in f.readline().split()[1:9]]
    except (OSError, ValueError):
        return None


def _host_load(before, after) -> dict | None:
    """The fractions of the machine's CPU time idle and stolen by its hypervisor between two
    readings: a virtual machine's steal pauses the emulator's real-time loop too."""
    if before is None or after is None:
        return None
    d = [b - a for a, b in zip(before, after)]
    total = sum(d) or 1
    return {"idle": round((d[3] + d[4]) / total, 3), "steal": round(d[7] / total, 3)}


def table2_ursim(out_dir, tasks, methods=DEFAULT_METHODS, episodes: int = 20, refine_episodes: int = 5,
                 host: str = "127.0.0.1", progress: bool = True) -> dict:
    """Each task's methods on the lock-step twin and through ur-rtde against `cbl ursim`, on
    the same ICs; OUT/table2-ursim.json and .md. Finished reports are kept and reused."""
    out_dir = Path(out_dir)
    _check_methods(methods)
    result = {"episodes": episodes, "refine_episodes": refine_episodes, "tasks": {}}
    for task in tasks:
        twin = _twin_rows(out_dir, task, methods, episodes, refine_episodes, progress)
        rows = {}
        for method in methods:
            run_dir = out_dir / "table2-ursim" / task / method
            done = run_dir / "report.json"
            report = _finished(done, episodes, refine_episodes)
            if report is None:
                emulator = EmulatorProcess(host, "--task", task, "--discrepancy", "table2", "--seed", str(IC_STREAM),
                                               log_path=run_dir / "ursim.log")
                ticks = _cpu_ticks()
                try:
                    report = run_bridge(task, f"ur-rtde://{host}", "ursim", method, episodes=episodes,
                                        refine_episodes=refine_episodes, seed=IC_STREAM, run_dir=run_dir,
                                        progress=progress)
                finally:
                    report_stats = emulator.close()
                report["ursim"] = report_stats
                report["host_cpu"] = _host_load(ticks, _cpu_ticks())
                report["git_commit"] = git_commit()
                atomic_write_text(done, json.dumps(report, indent=2))
            rows[method] = report
        result["tasks"][task] = {m: {"twin": {**twin[m]["total"], "git_commit": twin[m].get("git_commit")},
                                     "ursim": {**rows[m]["total"], "controller": rows[m].get("controller"),
                                               "robot_stats": rows[m].get("robot_stats"),
                                               "emulator": rows[m].get("ursim"),
                                               "host_cpu": rows[m].get("host_cpu"),
                                               "git_commit": rows[m].get("git_commit")}}
                                 for m in methods}
    atomic_write_text(out_dir / "table2-ursim.json", json.dumps(result, indent=2))
    atomic_write_text(out_dir / "table2-ursim.md", _markdown_ursim(result))
    return result


def _markdown_ursim(res: dict) -> str:
    lines = [f"# Table II through ur-rtde against cbl ursim, {res['episodes']} ICs per task", "",
             "The same ICs and discrepancies as the lock-step twin; the bridge drives the emulated UR5 "
             "(CB-series, 125 Hz) through the genuine ur-rtde client in wall-clock time, and reads the "
             "emulator's camera. Targets: success at least the twin's minus 5 points, timing within 10% "
             "of the mirror's, 0 refusals, no servo period's step above the loop's limit.", "",
             "| task | method | success, twin | success, ursim | timing ratio | largest step (mm) / limit | "
             "servoL refused | refusals | robot holds | collisions | emulator's late periods | host CPU stolen | commit |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for task, methods in res["tasks"].items():
        for m, r in methods.items():
            tw, us = r["twin"], r["ursim"]
            limit = (us.get("robot_stats") or {}).get("step_limit_mm")
            lines.append(f"| {task} | {m} | {tw['success_rate']:.0%} | {us['success_rate']:.0%} | "
                         f"{us['timing_ratio']} | {us['max_step_mm']} / {limit} | {us['servo_false']} | "
                         f"{us['refusals']} | {us.get('robot_holds', 0)} | {us['collision_rate']:.0%} | "
                         f"{_late(us.get('emulator'))} | {_stolen(us.get('host_cpu'))} | {us.get('git_commit') or ''} |")
    return "\n".join(lines) + "\n"


def _late(emulator) -> str:
    e = emulator or {}
    return f"{e['long_periods'] / e['periods']:.1%}" if e.get("periods") else ""


def _stolen(host_cpu) -> str:
    return f"{host_cpu['steal']:.0%}" if host_cpu else ""
