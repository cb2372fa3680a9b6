"""`cbl chaos` and `cbl soak`: the command lines of the fault-injection suite (cbl/chaos/)
and the soak (cbl/chaos/soak.py)."""
from __future__ import annotations

import json
from pathlib import Path

from cbl_core.atomic import atomic_write_text

from . import args as a


def add_parsers(sub) -> None:
    from cbl.chaos.cases import CASES

    ch = sub.add_parser(
        "chaos", help="fault injection: kill actors and the learner, cut links, fuzz every key",
        description="Runs the fault-injection suite with real processes and real Zenoh on loopback and "
        "prints a table: each case injects its fault into a small run (SAC-GMM on the simple push), lets it "
        "finish by its own budget, and checks that nothing the actors finished was lost or stored twice. "
        "Cases: " + ", ".join(CASES) + ". The cut-link and router-kill cases need root (network "
        "namespaces) and say so where they cannot run. RUN_DIR/<case>/ keeps each case's run and log; "
        "RUN_DIR/chaos.json the table.")
    ch.add_argument("--run-dir", required=True, help="directory for the cases' runs (each case's folder is replaced)")
    ch.add_argument("--case", choices=list(CASES), default=None, help="one case (default: all)")
    ch.add_argument("--quick", action="store_true", help="the short versions the tests run")
    ch.add_argument("--json", action="store_true", help="print the rows as JSON")
    ch.set_defaults(func=cmd_chaos)
    sk = sub.add_parser(
        "soak", help="a long run whose learner and actor memory must stay flat",
        description="Trains SAC-GMM on the simple push with two actors for --minutes and samples the "
        "resident memory of the learner and each actor every 5 s. Prints their memory at the start (after "
        "a 30 s warm-up) and at the end, and their growth; the learner's is set beside the bytes of the "
        "replay rows stored meanwhile. Exits 1 where a process grew more than 50 MB beyond that.")
    sk.add_argument("--run-dir", required=True, help="the run's directory (replaced)")
    sk.add_argument("--minutes", type=a.positive_float, default=30.0, help="length of the run (default 30)")
    sk.add_argument("--json", action="store_true")
    sk.set_defaults(func=cmd_soak)


def cmd_chaos(args) -> int:
    from cbl.chaos.cases import run_chaos

    rows = run_chaos(args.run_dir, args.case, quick=args.quick, progress=not args.json)
    Path(args.run_dir).mkdir(parents=True, exist_ok=True)
    atomic_write_text(Path(args.run_dir) / "chaos.json", json.dumps(rows, indent=1))
    if args.json:
        print(json.dumps(rows))
    else:
        print(table(rows))
    return 0 if all(r["passed"] for r in rows) else 1


def cmd_soak(args) -> int:
    import shutil

    from cbl.chaos.soak import soak

    if Path(args.run_dir).exists():
        shutil.rmtree(args.run_dir)
    res = soak(args.run_dir, args.minutes, progress=not args.json)
    atomic_write_text(Path(args.run_dir) / "soak.json", json.dumps(res, indent=1))
    if args.json:
        print(json.dumps(res))
    else:
        for name, p in res.get("processes", {}).items():
            print(f"{name}: {p['start_mb']} MB -> {p['end_mb']} MB ({p['growth_mb']:+} MB, allowed {p['allowed_mb']})")
        print(("flat" if res["passed"] else f"NOT flat: {res['why']}")
              + f" over {res.get('window_s')} s, {res.get('transitions_in_window')} transitions stored")
    return 0 if res["passed"] else 1


def table(rows: list) -> str:
    cols = ["case", "passed", "seconds", "lost", "duplicated", "rows_sent", "replay_rows", "resent", "kills",
            "actor_restarts", "learner_restarts", "reconnect_s", "messages", "accounted"]
    cols = [c for c in cols if any(c in r for r in rows)]
    out = ["| " + " | ".join(cols) + " | why |", "|" + "---|" * (len(cols) + 1)]
    for r in rows:
        out.append("| " + " | ".join(str(r.get(c, "")) for c in cols) + f" | {r.get('why', '')} |")
    return "\n".join(out)

