"""`cbl learner`, `cbl actors`, `cbl router` and `cbl status`: the roles of a run spread
over several hosts (README, "Quick start"; docs/architecture.md). Each handler only wires
a role to its endpoints; the roles themselves live in learner/ and actors/."""
from __future__ import annotations

import json
import os
import signal
import socket
import sys
import time
from pathlib import Path

from cbl_core.errors import CBLError
from cbl_core.names import actor_base_seed


def _zenoh_args(args, listen_default=None) -> dict:
    """Session options from --zenoh-config, --listen and --connect; the endpoint options
    override the file's, and `listen_default` applies only without a file."""
    out = {"config_file": getattr(args, "zenoh_config", None)}
    listen = getattr(args, "listen", None) or (None if out["config_file"] else listen_default)
    if listen:
        out["listen"] = [listen]
    if getattr(args, "connect", None):
        out["connect"] = [args.connect]
    return out


def _need_connect(args) -> None:
    """cbl actors / cbl status: --run-dir fills --connect and --run from the run's endpoint
    file; then an endpoint must be known."""
    if getattr(args, "run_dir", None):
        from .launcher import read_endpoint

        ep = read_endpoint(args.run_dir)
        args.connect = args.connect or ep["connect"]
        args.run = args.run or ep["run"]
    if not args.connect and not args.zenoh_config:
        raise CBLError("give --connect ENDPOINT (e.g. tcp/learner-host:7447), --run-dir of a run on this host, "
                       "or a --zenoh-config that connects")


def _interrupt(*_):
    raise KeyboardInterrupt


def _stop_on_sigterm() -> None:
    # A service manager stops roles with SIGTERM: end as on Ctrl-C (clean undeclare, checkpoint).
    signal.signal(signal.SIGTERM, _interrupt)


# ----------------------------------------------------------------------------- learner
def cmd_learner(args) -> int:
    from learner.training_loop import check_budgets, run_learner

    from .commands import finish_distributed, resolve_run_args
    from .launcher import DEFAULT_LISTEN, announce_endpoint, make_run_config, run_id_for

    check_budgets(args.budget_episodes, args.budget_updates, args.budget_seconds)
    checkpoint = resolve_run_args(args)
    run_config, sac_cfg = make_run_config(args.task, args.method, args.seed, not args.json, checkpoint,
                                          replay_capacity=args.replay_capacity, settings=args.settings)
    run = args.run or run_id_for(args.run_dir)
    if args.listen or not args.zenoh_config:  # a config file's own endpoints stand as they are
        Path(args.run_dir).mkdir(parents=True, exist_ok=True)
        args.listen = announce_endpoint(run, args.run_dir, args.listen, progress=not args.json)
    zargs = _zenoh_args(args, DEFAULT_LISTEN)
    _stop_on_sigterm()
    if not args.json:
        where = " ".join(zargs.get("listen", [])) or f"the endpoints of {zargs['config_file']}"
        print(f"learner of run {run} listening on {where}"
              + (f", connected to {args.connect}" if args.connect else "")
              + f"; join it with: cbl actors --connect {where.replace('0.0.0.0', socket.gethostname())}",
              file=sys.stderr)
    res = run_learner(run, run_config, sac_cfg, args.run_dir, args.budget_episodes, args.budget_updates,
                      args.budget_seconds, zenoh_args=zargs, resume=bool(args.resume),
                      progress=not args.json, broadcast_every=args.broadcast_every,
                      max_message_bytes=args.max_message_mb)
    return finish_distributed(res, args)


# ----------------------------------------------------------------------------- actors
def cmd_actors(args) -> int:
    from actors.supervisor import ActorSupervisor

    _need_connect(args)
    prefix = args.id_prefix or f"{socket.gethostname()}-{os.getpid()}-actor"
    seed = args.seed if args.seed is not None else actor_base_seed(os.getpid())
    _stop_on_sigterm()
    sup = ActorSupervisor(_zenoh_args(args), args.num, run=args.run, id_prefix=prefix, base_seed=seed,
                          supervisor_id=prefix + "-sup", wait_for_learner=args.wait, run_dir=args.out,
                          spool_messages=args.spool_messages, max_message_bytes=args.max_message_mb)
    print(f"{args.num} actors ({prefix}0..) joining run {sup.run} "
          f"({sup.run_config['method']} on {sup.run_config['task']}) at {args.connect or args.zenoh_config}", file=sys.stderr)
    try:
        restarts = sup.run_until_stopped(log=lambda m: print(m, file=sys.stderr))
    except KeyboardInterrupt:
        restarts = sup.restarts
    finally:
        sup.close()
    print(json.dumps({"run": sup.run, "actors": args.num, "restarts": restarts}) if args.json
          else f"actors stopped ({restarts} restarts)")
    return 0


# ----------------------------------------------------------------------------- router
def cmd_router(args) -> int:
    from cbl_core.zenoh_session import open_session

    zargs = _zenoh_args(args, "tcp/0.0.0.0:7447")
    session = open_session(mode="router", **zargs)
    _stop_on_sigterm()
    where = " ".join(zargs.get("listen", [])) or f"the endpoints of {args.zenoh_config}"
    print(f"Zenoh router listening on {where} (zid {session.zid()}); Ctrl-C stops it", file=sys.stderr)
    t0 = time.monotonic()
    try:
        while args.seconds is None or time.monotonic() - t0 < args.seconds:
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        session.close()
    return 0


# ----------------------------------------------------------------------------- status
def query_status(zenoh_args: dict, run: str | None = None, timeout: float = 3.0) -> dict:
    """A live run's state: actors from liveliness, counters from the learner's queryable."""
    from cbl_core import wire
    from cbl_core.zenoh_session import open_session

    session = open_session(**zenoh_args)
    try:
        time.sleep(0.3)  # let the links come up before asking
        # One liveliness snapshot for runs, learner and actors, so they cannot disagree.
        tokens = [str(r.ok.key_expr).split("/") for r in
                  session.liveliness().get(wire.key("*", "alive", "**"), timeout=timeout) if r.ok is not None]
        runs = sorted({t[1] for t in tokens if t[2:] == ["alive", "learner"]})
        if run is None:
            if not runs:
                raise CBLError("no live cbl run (no learner liveliness token) via "
                               + " ".join(zenoh_args.get("connect") or zenoh_args.get("listen") or ["the config"]))
            if len(runs) > 1:
                raise CBLError(f"several runs are live ({', '.join(runs)}); choose one with --run")
            run = runs[0]
        actors = sorted(t[4] for t in tokens if t[1] == run and len(t) == 5 and t[2:4] == ["alive", "actor"])
        learner_alive = run in runs
        rejects = wire.RejectCounter()
        st = None
        for r in session.get(wire.key(run, "status"), timeout=timeout):
            if r.ok is not None:
                st = rejects.decode(r.ok.payload.to_bytes(), "learner_status", "learner") or st
    finally:
        session.close()
    out = {"run": run, "learner_alive": learner_alive, "live_actors": len(actors), "actors": actors}
    if st is None:
        return {**out, "learner_version": None, "transitions": None, "rejected_messages": None,
                "policy_lag": None}
    f = st.fields
    return {**out, "learner_version": f["version"], "transitions": f["transitions"], "updates": f["updates"],
            "updates_owed": f["updates_owed"], "max_updates_owed": f["max_updates_owed"],
            "replay_size": f["replay_size"], "episodes": f["episodes"],
            "success_rate": f["successes"] / max(1, f["episodes"]), "rejected_messages": f["rejected_messages"],
            "duplicates": f["duplicates"], "out_of_order": f["out_of_order"], "actor_restarts": f["actor_restarts"], "policy_lag": f["policy_lag"], "uptime_s": f["uptime_s"]}


def cmd_status(args) -> int:
    _need_connect(args)
    st = query_status(_zenoh_args(args), args.run, args.timeout)
    if args.json:
        print(json.dumps(st))
        return 0
    lag = st["policy_lag"] or {}
    print(f"run {st['run']}: learner {'alive' if st['learner_alive'] else 'gone'}, "
          f"weights v{st['learner_version']}, {st['transitions']} transitions, {st.get('updates')} updates "
          f"({st.get('updates_owed')} owed; actors wait above {st.get('max_updates_owed')}), "
          f"{st['rejected_messages']} rejected messages, {st.get('duplicates')} duplicates and "
          f"{st.get('out_of_order')} out-of-order messages dropped, policy lag mean {lag.get('mean')}\n"
          f"{st['live_actors']} live actors: {' '.join(st['actors']) or '-'}")
    return 0
