"""The `cbl experiment ...` commands: the studies that make the paper's figures
(cbl/experiments.py, cbl/table1.py, cbl/exploration.py), wired to the CLI."""
from __future__ import annotations

from pathlib import Path

from cbl_core.errors import CBLError

from .commands import _print, committed_policy


def cmd_experiment_bootstrap(args) -> int:
    from .experiments import bootstrap_study

    ckpt = args.checkpoint or committed_policy(args.task)
    if not Path(ckpt).is_file():
        raise CBLError(f"no pi-hat: {ckpt} not found (give --checkpoint)")
    res = bootstrap_study(args.task, ckpt, args.out, args.ics, args.short, args.long, args.search,
                          progress=not args.json)
    brief = {name: {k: v for k, v in s.items() if not k.startswith(("curve", "runs"))} for name, s in res["sets"].items()}
    lines = [f"{name}: " + ", ".join(f"{k} {v if isinstance(v, int) else f'{v:.0%}'}" for k, v in b.items()
                                     if v is not None) for name, b in brief.items()]
    _print({"task": res["task"], "out": args.out, "sets": brief}, args.json,
           "\n".join(lines) + f"\nwrote {args.out}/bootstrap.json and bootstrap.png")
    return 0


def cmd_experiment_table1(args) -> int:
    from .table1 import table1

    res = table1(args.out, args.task, args.quick, args.seeds, args.episodes, args.eval_episodes,
                 args.eval_seed, args.actors, progress=not args.json)
    brief = {t: {m: {"mean": r["mean"], "min": r["min"]} for m, r in row["methods"].items()}
             for t, row in res["tasks"].items()}
    text = (Path(args.out) / "table1.md").read_text()
    _print({"out": args.out, "tasks": brief, "git_commit": res["git_commit"]}, args.json,
           text + f"\nwrote {args.out}/table1.md, table1.json and fig4.png")
    return 0


def cmd_experiment_exploration(args) -> int:
    from .exploration import exploration_sweep

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    res = exploration_sweep(args.task, args.out, args.scales, methods, args.episodes, args.seeds,
                            args.eval_episodes, progress=not args.json)
    lines = [f"{r['method']:24s} std {r['sigma']:<5g} seed {r['seed']}: training success {r['train_success']:.0%}, "
             f"collisions {r['train_collisions']:.0%}, violations {r['train_violations']:.0%}; "
             f"evaluation {r['eval_success']:.0%}" for r in res["runs"]]
    _print({k: v for k, v in res.items()}, args.json,
           "\n".join(lines) + f"\nwrote {args.out}/exploration.json and exploration.png")
    return 0
