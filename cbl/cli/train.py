"""`cbl train`, `cbl eval`, `cbl refine`: train a refinement policy (one process or the
distributed system), evaluate a method on held-out ICs, refine a policy on one IC."""
from __future__ import annotations

from cbl_core.errors import CBLError

from . import args as a


def add_parsers(sub) -> None:
    tr = sub.add_parser("train", help="train a refinement policy (Table I methods)",
                        description="Train METHOD on TASK. Writes RUN_DIR/metrics.csv, RUN_DIR/policy.pt "
                        "(policy, skill model, configuration), RUN_DIR/learning_curve.png.")
    tr.add_argument("--local", action="store_true", help="single process (no Zenoh); uses --episodes")
    tr.add_argument("--resume", metavar="RUN_DIR", default=None,
                    help="continue a distributed run from RUN_DIR/policy.pt (task and method from it)")
    tr.add_argument("--actors", type=a.positive_int, default=None,
                    help="actor processes (default: the cores left after the learner, at least 1)")
    a.add_budgets(tr)
    a.add_bounds(tr)
    tr.add_argument("--listen", type=a.endpoint, default=None, help=a.LISTEN_HELP + "; where the default is taken, "
                    "a free port on 127.0.0.1, written to RUN_DIR/endpoint.json")
    tr.add_argument("--task", type=a.task, default=None, help=a.TASK_HELP + " (required unless --resume)")
    tr.add_argument("--method", type=a.method, default=None, help=a.METHOD_HELP + " (required unless --resume)")
    tr.add_argument("--episodes", type=a.positive_int, default=1000, help="training episodes (default 1000)")
    tr.add_argument("--seed", type=a.seed, default=0)
    a.add_settings(tr)
    tr.add_argument("--run-dir", default=None, help="output directory (required unless --resume)")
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


def resolve_run_args(args):
    """--resume RUN_DIR fills --task, --method and --run-dir from its checkpoint (returned,
    else None); then all three must be there. For cbl train and cbl learner."""
    checkpoint = None
    if args.resume and args.settings is not None:
        raise CBLError("--settings does not combine with --resume: a resumed run keeps the settings it started with")
    args.settings = args.settings or "project"
    if args.resume:
        from cbl.run.launcher import resume_checkpoint

        checkpoint = resume_checkpoint(args.resume)
        args.task, args.method, args.run_dir = checkpoint["task"], checkpoint["method"], args.resume
    missing = [n for n in ("task", "method", "run_dir") if getattr(args, n) is None]
    if missing:
        raise CBLError("missing " + ", ".join("--" + n.replace("_", "-") for n in missing))
    return checkpoint


def finish_distributed(res: dict, args) -> int:
    """Evaluate (unless --eval-episodes 0) and print the end of a distributed run."""
    from actors.evaluation import evaluate

    if args.eval_episodes:
        res["evaluation"] = evaluate(res["task"], res["method"], res["checkpoint"], args.eval_episodes, args.seed)
    print_training_result(res, args.json)
    return 0


def cmd_train(args) -> int:
    if args.resume and args.local:
        raise CBLError("--resume continues a distributed run; it does not combine with --local")
    checkpoint = resolve_run_args(args)
    if not args.local:
        return _train_distributed(args, checkpoint)
    from cbl.run.launcher import train_local

    res = train_local(args.task, args.method, args.episodes, args.seed, args.run_dir,
                      progress=not args.json, replay_capacity=args.replay_capacity, settings=args.settings)
    a.print_result(res, args.json, f"trained {res['method']} on {res['task']} for {res['episodes']} episodes "
                   f"({res['transitions']} transitions, {res['updates']} updates, {res['seconds']:.0f} s); "
                   f"final training success rate {res['final_success_rate']:.0%} -> {res['checkpoint']}")
    return 0


def _train_distributed(args, checkpoint) -> int:
    from cbl.run.launcher import default_actors, train_distributed

    res = train_distributed(args.task, args.method, args.actors or default_actors(), args.run_dir,
                            args.budget_episodes, args.budget_updates, args.budget_seconds,
                            listen=args.listen, seed=args.seed, progress=not args.json,
                            resume=bool(args.resume), broadcast_every=args.broadcast_every,
                            checkpoint=checkpoint, replay_capacity=args.replay_capacity,
                            spool_messages=args.spool_messages, max_message_bytes=args.max_message_mb,
                            settings=args.settings)
    return finish_distributed(res, args)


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
