"""`cbl experiment table2`: the paper's Table II analogue. Each method runs the hardware
bridge (cbl/bridge_command.py) on the twin with the Table II discrepancies
(bridge.twin.TABLE_II), on the same ICs; a method's finished report is kept and reused."""
from __future__ import annotations

import json
import subprocess
from pathlib import Path

from cbl_core.atomic import atomic_write_text
from cbl_core.errors import CBLError

from .bridge_command import IC_STREAM, METHODS, run_bridge

DEFAULT_METHODS = ("gmm", "sac-gmm", "sac-gmm-hap")
PAPER = {"gmm": "20%", "sac-gmm": "40%", "sac-gmm-hap": "70%"}  # the paper's Table II, real UR5


def _commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parent, timeout=10).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def table2(out_dir, task: str = "CBL-CubePushDifficult-v0", methods=DEFAULT_METHODS, episodes: int = 20,
           refine_episodes: int = 5, progress: bool = True) -> dict:
    out_dir = Path(out_dir)
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise CBLError(f"--methods: unknown {', '.join(bad) or '(none given)'}; known: {', '.join(METHODS)}")
    rows = {}
    for method in methods:
        run_dir = out_dir / "table2" / task / method
        done = run_dir / "report.json"
        report = None
        if done.is_file():
            try:
                report = json.loads(done.read_text())
            except (OSError, ValueError):
                report = None
            if report is not None and (report.get("refine_episodes") != refine_episodes
                                       or len(report.get("episodes", [])) != episodes):
                raise CBLError(f"{done} holds another budget; use another --out")
        if report is None:
            report = run_bridge(task, "twin", "twin", method, episodes=episodes, refine_episodes=refine_episodes,
                                seed=IC_STREAM, run_dir=run_dir, progress=progress)
            report["git_commit"] = _commit()
            atomic_write_text(done, json.dumps(report, indent=2))
        rows[method] = report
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
