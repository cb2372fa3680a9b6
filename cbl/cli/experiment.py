"""`cbl experiment bootstrap|table1|table2|exploration`: the studies that make the paper's
figures (cbl/experiments/), wired to the CLI (parsers and handlers)."""
from __future__ import annotations

from pathlib import Path

from cbl_core.errors import CBLError
from cbl_core.names import SETTINGS

from . import args as a


def add_parsers(sub) -> None:
    ex = sub.add_parser("experiment", help="studies that make the paper's figures")
    ex_sub = ex.add_subparsers(dest="experiment", required=True)
    bs = ex_sub.add_parser("bootstrap", help="few-shot refinement from pi-hat vs from the GMM on new ICs",
                           description="On --ics random new ICs and on up to --ics new ICs where pi-hat fails "
                           "zero-shot: pi-hat zero-shot, refinement from pi-hat for up to --short episodes, and "
                           "refinement from an untrained policy (the GMM) for up to --short and --long. Writes "
                           "OUT/bootstrap.json and OUT/bootstrap.png.")
    bs.add_argument("--task", type=a.task, required=True, help=a.TASK_HELP)
    bs.add_argument("--checkpoint", default=None,
                    help="pi-hat (default: the committed results/policies/<task>-sac-gmm-hap.pt)")
    bs.add_argument("--out", required=True, help="output directory")
    bs.add_argument("--ics", type=a.positive_int, default=20, help="ICs per set (default 20)")
    bs.add_argument("--short", type=a.positive_int, default=5, help="few-shot budget (default 5 episodes)")
    bs.add_argument("--long", type=a.positive_int, default=50, help="long budget from the GMM (default 50)")
    bs.add_argument("--search", type=a.positive_int, default=200,
                    help="ICs searched for ones where pi-hat fails (default 200)")
    bs.add_argument("--json", action="store_true")
    bs.set_defaults(func=cmd_experiment_bootstrap)
    t1 = ex_sub.add_parser(
        "table1", help="the paper's Table I and Fig. 4: every method on every task, several seeds",
        description="Trains the learning methods (sac, sac-gmm, sac-gmm-baseline-poses, sac-gmm-hap, and with "
        "--settings paper also sac-gmm-hap-clearance) through the distributed system with the same episode "
        "budget per task and the same settings, --seeds seeds each, "
        "evaluates every run and the GMM on the same held-out ICs, and writes OUT/table1.md, "
        "OUT/table1.json and OUT/fig4.png. Finished runs are kept and skipped when run again, so the "
        "table can be built one task at a time. Full settings: 3 seeds x 1000 episodes, 50 ICs; 5 to 8 "
        "minutes per run on 2 idle cores.")
    t1.add_argument("--out", required=True, help="output directory (runs/ and the table)")
    t1.add_argument("--task", type=a.task, default=None, help="one task only (default: all three)")
    t1.add_argument("--quick", action="store_true",
                    help="the same pipeline at a tiny budget (1 seed, 4 episodes, 2 ICs): a smoke test")
    t1.add_argument("--seeds", type=a.positive_int, default=None, help="training seeds per method (default 3)")
    t1.add_argument("--episodes", type=a.positive_int, default=None, help="training episodes per run (default 1000)")
    t1.add_argument("--eval-episodes", type=a.positive_int, default=None, help="held-out ICs per run (default 50)")
    t1.add_argument("--eval-seed", type=a.seed, default=99, help="seed of the held-out ICs (default 99)")
    t1.add_argument("--actors", type=a.positive_int, default=2, help="actor processes per run (default 2)")
    t1.add_argument("--settings", choices=SETTINGS, default="project",
                    help="project (default): this project's settings, the table in results/table1.md | paper: "
                    "exploration as wide as the paper's, the paper's constraint in training only, no constraint at "
                    "evaluation, and HAP with this project's tool check as a column of its own (one --out per "
                    "settings)")
    t1.add_argument("--json", action="store_true")
    t1.set_defaults(func=cmd_experiment_table1)
    t2 = ex_sub.add_parser(
        "table2", help="the paper's Table II analogue: the bridge on the twin with discrepancies",
        description="Runs cbl bridge --robot twin --camera twin for each of --methods on the same --episodes "
        "ICs with the Table II discrepancies (base 1.1 cm off, cube 1 cm off, pixel noise, friction 0.7x, "
        "mass 1.3x, one control period of latency), and writes OUT/table2.md and OUT/table2.json. A "
        "method's finished report (OUT/table2/<task>/<method>/report.json) is kept and reused.")
    t2.add_argument("--out", required=True, help="output directory")
    t2.add_argument("--task", default=None, help="the task (default CBL-CubePushDifficult-v0, the paper's; with "
                    "--robot ursim every task), or a comma-separated list, or all")
    t2.add_argument("--robot", choices=("twin", "ursim"), default="twin",
                    help="twin: the lock-step twin (default); ursim: also through the genuine ur-rtde client against "
                    "`cbl ursim` in wall-clock time, beside the twin's figures (OUT/table2-ursim.md)")
    t2.add_argument("--ursim-host", default="127.0.0.1", help="the loopback address cbl ursim binds (default 127.0.0.1)")
    t2.add_argument("--methods", default="gmm,sac-gmm,sac-gmm-hap", help="comma-separated (default gmm,sac-gmm,sac-gmm-hap)")
    t2.add_argument("--episodes", type=a.positive_int, default=20, help="ICs (default 20)")
    t2.add_argument("--refine-episodes", type=a.nonneg_int, default=5, help="refinement episodes per IC (default 5)")
    t2.add_argument("--json", action="store_true")
    t2.set_defaults(func=cmd_experiment_table2)
    xp = ex_sub.add_parser(
        "exploration", help="does the constraint matter? the SAC-GMM methods at wider and wider exploration",
        description="For each exploration scale (the actor's initial std, held by a matching entropy "
        "target), trains sac-gmm, sac-gmm-baseline-poses and sac-gmm-hap on one task in one process each, "
        "and reports training success and collisions and the final weights' evaluation success. Writes "
        "OUT/exploration.json and OUT/exploration.png; finished runs are kept and skipped.")
    xp.add_argument("--task", type=a.task, default="CBL-CubePushDifficult-v0", help=a.TASK_HELP)
    xp.add_argument("--out", required=True, help="output directory")
    xp.add_argument("--scales", type=a.float_list, default=[0.1, 0.3, 1.0],
                    help="comma-separated stds (default 0.1,0.3,1.0: the default up to the widest)")
    xp.add_argument("--methods", default="sac-gmm,sac-gmm-baseline-poses,sac-gmm-hap",
                    help="comma-separated, of the three SAC-GMM methods (default all)")
    xp.add_argument("--episodes", type=a.positive_int, default=1000, help="training episodes per run")
    xp.add_argument("--seeds", type=a.positive_int, default=1, help="training seeds per point (default 1)")
    xp.add_argument("--eval-episodes", type=a.positive_int, default=50, help="held-out ICs per run (default 50)")
    xp.add_argument("--json", action="store_true")
    xp.set_defaults(func=cmd_experiment_exploration)


def cmd_experiment_bootstrap(args) -> int:
    from cbl.experiments.bootstrap import bootstrap_study

    from cbl_core.checkpoint import committed_policy

    ckpt = args.checkpoint or committed_policy(args.task)
    if not Path(ckpt).is_file():
        raise CBLError(f"no pi-hat: {ckpt} not found (give --checkpoint)")
    res = bootstrap_study(args.task, ckpt, args.out, args.ics, args.short, args.long, args.search,
                          progress=not args.json)
    brief = {name: {k: v for k, v in s.items() if not k.startswith(("curve", "runs"))} for name, s in res["sets"].items()}
    lines = [f"{name}: " + ", ".join(f"{k} {v if isinstance(v, int) else f'{v:.0%}'}" for k, v in b.items()
                                     if v is not None) for name, b in brief.items()]
    a.print_result({"task": res["task"], "out": args.out, "sets": brief}, args.json,
           "\n".join(lines) + f"\nwrote {args.out}/bootstrap.json and bootstrap.png")
    return 0


def cmd_experiment_table1(args) -> int:
    from cbl.experiments.table1 import table1

    res = table1(args.out, args.task, args.quick, args.seeds, args.episodes, args.eval_episodes,
                 args.eval_seed, args.actors, progress=not args.json, settings_name=args.settings)
    brief = {t: {m: {"mean": r["mean"], "min": r["min"]} for m, r in row["methods"].items()}
             for t, row in res["tasks"].items()}
    text = (Path(args.out) / "table1.md").read_text()
    a.print_result({"out": args.out, "tasks": brief, "git_commit": res["git_commit"]}, args.json,
           text + f"\nwrote {args.out}/table1.md, table1.json and fig4.png")
    return 0


def cmd_experiment_exploration(args) -> int:
    from cbl.experiments.exploration import exploration_sweep

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    res = exploration_sweep(args.task, args.out, args.scales, methods, args.episodes, args.seeds,
                            args.eval_episodes, progress=not args.json)
    lines = [f"{r['method']:24s} std {r['sigma']:<5g} seed {r['seed']}: training success {r['train_success']:.0%}, "
             f"collisions {r['train_collisions']:.0%}, violations {r['train_violations']:.0%}; "
             f"evaluation {r['eval_success']:.0%}" for r in res["runs"]]
    a.print_result({k: v for k, v in res.items()}, args.json,
           "\n".join(lines) + f"\nwrote {args.out}/exploration.json and exploration.png")
    return 0


def cmd_experiment_table2(args) -> int:
    from cbl.experiments.table2 import table2

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    from actors.envs import check_task
    from bridge.scenes import SCENE_TASKS

    # "all": every task the bridge has a scene for (the shelf has none yet)
    default = ",".join(SCENE_TASKS) if args.robot == "ursim" else "CBL-CubePushDifficult-v0"
    tasks = [check_task(x.strip()) for x in (args.task or default).replace("all", ",".join(SCENE_TASKS)).split(",") if x.strip()]
    if args.robot == "ursim":
        from cbl.experiments.table2 import table2_ursim

        res = table2_ursim(args.out, tasks, methods, args.episodes, args.refine_episodes, host=args.ursim_host,
                           progress=not args.json)
        a.print_result(res, args.json, (Path(args.out) / "table2-ursim.md").read_text()
               + f"wrote {args.out}/table2-ursim.md and table2-ursim.json")
        return 0
    if len(tasks) != 1:
        raise CBLError("--robot twin runs one --task at a time")
    res = table2(args.out, tasks[0], methods, args.episodes, args.refine_episodes, progress=not args.json)
    a.print_result(res, args.json, (Path(args.out) / "table2.md").read_text() + f"wrote {args.out}/table2.md and table2.json")
    return 0
