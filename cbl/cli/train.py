"""`cbl train`, `cbl eval`, `cbl refine`: train a refinement policy (one process or the
distributed system), evaluate a method on held-out ICs, refine a policy on one IC."""
from __future__ import annotations

from cbl_core.errors import CBLError

from . import args as a

# The RunConfig fields `cbl train` takes (cbl_core/run_config.py); `cbl learner` takes LEARNER_SETTINGS.
TRAIN_SETTINGS = ("task", "method", "run_dir", "seed", "settings", "local", "episodes", "actors", "budget_episodes",
                  "budget_updates", "budget_seconds", "broadcast_every", "eval_episodes", "replay_capacity",
                  "spool_messages", "max_message_bytes", "max_messages_per_s", "listen")
LEARNER_SETTINGS = tuple(n for n in TRAIN_SETTINGS if n not in ("local", "episodes", "actors", "spool_messages"))


def add_parsers(sub) -> None:
    tr = sub.add_parser("train", help="train a refinement policy (Table I methods)",
                        description="Train METHOD on TASK. Writes RUN_DIR/metrics.csv, RUN_DIR/policy.pt "
                        "(policy, skill model, configuration), RUN_DIR/summary.json (with the run's settings), "
                        "RUN_DIR/learning_curve.png. Settings come from the flags, or from --config RUN.toml "
                        "with the flags given overriding it; --print-config shows the result.")
    tr.add_argument("--resume", metavar="RUN_DIR", default=None,
                    help="continue a distributed run from RUN_DIR/policy.pt (task, method, seed and settings from it)")
    a.add_run_options(tr, TRAIN_SETTINGS)
    tr.add_argument("--json", action="store_true")
    tr.set_defaults(func=cmd_train)

    ev = sub.add_parser("eval", help="evaluate a method on ICs derived from --seed",
                        description="Prints task, method, episodes, success_rate, collision_rate, "
                        "violation_rate, mean_return. Evaluation ICs never overlap training ones.")
    ev.add_argument("--task", type=a.task, required=True, help=a.TASK_HELP)
    ev.add_argument("--method", type=a.method, required=True, help=a.METHOD_HELP)
    ev.add_argument("--checkpoint", default=None, help="policy.pt from cbl train (not needed for gmm)")
    ev.add_argument("--episodes", type=a.positive_int, default=20)
    ev.add_argument("--seed", type=a.seed, default=0)
    ev.add_argument("--json", action="store_true")
    ev.set_defaults(func=cmd_eval)

    rf = sub.add_parser("refine", help="few-shot refinement of a policy on one IC (paper section IV-C)",
                        description="Refines the checkpoint's policy on the IC of --ic-seed for --episodes "
                        "refinement episodes (each: a few stochastic rollouts in simulation, SAC updates, then "
                        "one deterministic execution whose success is reported). Prints task, ic_seed, "
                        "episodes, success_by_episode, first_success (1-based, or null) and seconds. "
                        "Without --checkpoint it starts from an untrained policy: the GMM.")
    rf.add_argument("--task", type=a.task, required=True, help=a.TASK_HELP)
    rf.add_argument("--checkpoint", default=None, help="policy.pt of a sac-gmm method (default: none, the GMM)")
    rf.add_argument("--method", type=a.method, default="sac-gmm-hap",
                    help="the method to refine without --checkpoint (default sac-gmm-hap)")
    rf.add_argument("--ic-seed", type=a.seed, required=True, help="the IC to adapt to (as env.reset(seed=...))")
    rf.add_argument("--episodes", type=a.positive_int, default=5, help="refinement episodes (default 5)")
    rf.add_argument("--seed", type=a.seed, default=0, help="seed of the refinement's own randomness")
    rf.add_argument("--json", action="store_true")
    rf.set_defaults(func=cmd_refine)


def resolve_run(args) -> tuple:
    """(RunConfig, the checkpoint resumed or None) of cbl train and cbl learner: --config and
    the flags over it; with --resume RUN_DIR, the task, method, seed and settings of its
    checkpoint. Then task, method and run directory must be known."""
    config, explicit = a.run_config_from(args)
    checkpoint = None
    if args.resume:
        from cbl.run.launcher import resumed_config

        config, checkpoint = resumed_config(config, args.resume, explicit)
    return config.require_run(), checkpoint


def print_config(config) -> int:
    """--print-config: the resolved settings as a run file."""
    print(config.to_toml(), end="")
    return 0


def finish_distributed(res: dict, args, config) -> int:
    """Evaluate (unless the config's eval_episodes is 0) and print the end of a distributed run."""
    from actors.evaluation import evaluate

    if config.eval_episodes:
        res["evaluation"] = evaluate(res["task"], res["method"], res["checkpoint"], config.eval_episodes, config.seed)
    print_training_result(res, args.json)
    return 0


def cmd_train(args) -> int:
    config, checkpoint = resolve_run(args)
    if args.resume and config.local:
        raise CBLError("--resume continues a distributed run; it does not combine with --local")
    if args.print_config:
        return print_config(config)
    if not config.local:
        from cbl.run.launcher import train_distributed

        return finish_distributed(train_distributed(config, progress=not args.json, checkpoint=checkpoint), args, config)
    from cbl.run.launcher import train_local

    res = train_local(config, progress=not args.json)
    a.print_result(res, args.json, f"trained {res['method']} on {res['task']} for {res['episodes']} episodes "
                   f"({res['transitions']} transitions, {res['updates']} updates, {res['seconds']:.0f} s); "
                   f"final training success rate {res['final_success_rate']:.0%} -> {res['checkpoint']}")
    return 0


def print_training_result(res: dict, as_json: bool) -> None:
    """The end of a distributed run (cbl train, cbl learner)."""
    ev = res.get("evaluation")
    n = res.get("actors")
    actors = f" with {n} actor{'' if n == 1 else 's'}" if n else ""
    a.print_result(res, as_json, f"trained {res['method']} on {res['task']}{actors}: "
                   f"{res['episodes']} episodes, {res['transitions']} transitions, {res['updates']} updates, "
                   f"weights v{res['weights_version']}, {res['actor_restarts']} restarts, {res['rejected_messages']} "
                   f"rejected messages in {res['seconds']:.0f} s"
                   + (f"; evaluation success {ev['success_rate']:.0%} over {ev['episodes']} ICs" if ev else "")
                   + f" -> {res['checkpoint']}")


def cmd_eval(args) -> int:
    from actors.evaluation import evaluate

    res = evaluate(args.task, args.method, args.checkpoint, args.episodes, args.seed,
                   progress=not args.json)
    a.print_result(res, args.json, f"{res['method']} on {res['task']}: success {res['success_rate']:.0%}, "
                   f"collision {res['collision_rate']:.0%}, violation {res['violation_rate']:.0%} over "
                   f"{res['episodes']} ICs (mean return {res['mean_return']:.2f})")
    return 0


def cmd_refine(args) -> int:
    from bridge.few_shot import refine

    res = refine(args.task, args.checkpoint, args.ic_seed, args.episodes, method=args.method, seed=args.seed)
    marks = "".join("+" if ok else "-" for ok in res["success_by_episode"])
    a.print_result(res, args.json, f"refined on IC {res['ic_seed']} of {res['task']}: {marks} "
                   f"(first success: {res['first_success'] or 'none'}) in {res['seconds']:.1f} s")
    return 0
