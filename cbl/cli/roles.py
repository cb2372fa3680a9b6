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

from . import args as a
from .train import LEARNER_SETTINGS



def add_parsers(sub) -> None:
    ln = sub.add_parser("learner", help="the learner role alone (actors join it from other hosts)",
                        description="Serve a run: SAC updates on what the actors publish, weights "
                        "broadcast, metrics.csv and checkpoints in RUN_DIR, stop at a budget, evaluate.")
    ln.add_argument("--resume", metavar="RUN_DIR", default=None, help="continue the run in RUN_DIR/policy.pt")
    a.add_run_options(ln, LEARNER_SETTINGS)
    ln.add_argument("--connect", type=a.endpoint, default=None, help="also connect to a router (cbl router)")
    ln.add_argument("--run", type=a.key_part, default=None, help="run id in the key expressions (default: RUN_DIR's name)")
    ln.add_argument("--zenoh-config", type=a.existing_file, default=None, help=a.ZENOH_CONFIG_HELP)
    ln.add_argument("--json", action="store_true")
    ln.set_defaults(func=cmd_learner)
    ac = sub.add_parser("actors", help="N supervised actor processes joining a learner",
                        description="Ask the learner at ENDPOINT for the run's configuration, start N "
                        "actor processes and restart any that exits or loses its liveliness token. "
                        "Stops when the learner stops the run, or on Ctrl-C.")
    a.add_joiner(ac, profiles=True)
    ac.add_argument("--num", type=a.positive_int, default=None,
                    help="actor processes (default: one per core, or one per per-actor --zenoh-config)")
    ac.add_argument("--seed", type=a.seed, default=None, help="seed of the IC streams (default from the pid)")
    ac.add_argument("--id-prefix", type=a.key_part, default=None, help="actor id prefix (default HOST-PID-actor)")
    a.add_run_options(ac, ("spool_messages", "max_message_bytes"), from_config=False)
    ac.add_argument("--wait", type=a.positive_float, default=120.0, help="seconds to wait for the learner")
    ac.add_argument("--out", default=None, help="write actors.json (actor id -> pid) and each actor's delivery "
                    "record (deliveries/<id>.json: messages sent, and what the learner acked) here")
    ac.set_defaults(func=cmd_actors)
    ro = sub.add_parser("router", help="a Zenoh router (Python session in router mode) for many hosts",
                        description="Learner and actors on several hosts can all connect to one router "
                        "instead of to each other.")
    ro.add_argument("--listen", type=a.endpoint, default=None, help="default tcp/0.0.0.0:7447 (or the config file's)")
    ro.add_argument("--seconds", type=a.positive_float, default=None, help="stop after this long (default: never)")
    ro.add_argument("--zenoh-config", type=a.existing_file, default=None, help=a.ZENOH_CONFIG_HELP)
    ro.set_defaults(func=cmd_router)
    st = sub.add_parser("status", help="a live run: actors, learner version, transitions, lag",
                        description="Live actors (from liveliness), learner version, transitions "
                        "received, rejected messages and policy lag of the run at ENDPOINT.")
    a.add_joiner(st)
    st.add_argument("--timeout", type=a.positive_float, default=3.0, help="seconds to wait for answers")
    st.set_defaults(func=cmd_status)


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
        from cbl.run.endpoint import read_endpoint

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
    from learner.training_loop import run_learner

    from cbl.run.endpoint import DEFAULT_LISTEN, announce_endpoint, run_id_for
    from cbl.run.launcher import make_run_config

    from .train import finish_distributed, print_config, resolve_run

    config, checkpoint = resolve_run(args)
    config.require_budget()
    if args.print_config:
        return print_config(config)
    run = args.run or run_id_for(config.run_dir)
    if config.listen or not args.zenoh_config:  # a config file's own endpoints stand as they are
        Path(config.run_dir).mkdir(parents=True, exist_ok=True)
        config = config.replace(listen=announce_endpoint(run, config.run_dir, config.listen, progress=not args.json))
    run_config, sac_cfg = make_run_config(config, not args.json, checkpoint)
    args.listen = config.listen
    zargs = _zenoh_args(args, DEFAULT_LISTEN)
    _stop_on_sigterm()
    if not args.json:
        where = " ".join(zargs.get("listen", [])) or f"the endpoints of {zargs['config_file']}"
        print(f"learner of run {run} listening on {where}"
              + (f", connected to {args.connect}" if args.connect else "")
              + f"; join it with: cbl actors --connect {where.replace('0.0.0.0', socket.gethostname())}",
              file=sys.stderr)
    res = run_learner(run, run_config, sac_cfg, zenoh_args=zargs, resume=bool(args.resume), progress=not args.json)
    return finish_distributed(res, args, config)


# ----------------------------------------------------------------------------- actors
def cmd_actors(args) -> int:
    from actors.supervisor import ActorSupervisor

    _need_connect(args)
    profiles = _actor_profiles(args)
    args.num = len(profiles) if profiles else (args.num or max(1, os.cpu_count() or 1))
    prefix = profiles[0][0] if profiles else (args.id_prefix or f"{socket.gethostname()}-{os.getpid()}-actor")
    seed = args.seed if args.seed is not None else actor_base_seed(os.getpid())
    _stop_on_sigterm()
    sup = ActorSupervisor(profiles[0][1] if profiles else _zenoh_args(args), args.num, run=args.run,
                          id_prefix=prefix, base_seed=seed, supervisor_id=prefix + "-sup", wait_for_learner=args.wait,
                          run_dir=args.out, spool_messages=args.spool_messages,
                          max_message_bytes=args.max_message_bytes, profiles=profiles)
    ids = ", ".join(p[0] for p in profiles) if profiles else prefix + "0.."
    where = args.connect or ("their profiles' endpoints" if profiles else args.zenoh_config)
    print(f"{args.num} actors ({ids}) joining run {sup.run} ({sup.run_config['method']} on "
          f"{sup.run_config['task']}) at {where}", file=sys.stderr)
    try:
        restarts = sup.run_until_stopped(log=lambda m: print(m, file=sys.stderr))
    except KeyboardInterrupt:
        restarts = sup.restarts
    finally:
        sup.close()
    print(json.dumps({"run": sup.run, "actors": args.num, "restarts": restarts}) if args.json
          else f"actors stopped ({restarts} restarts)")
    return 0


def _actor_profiles(args) -> list | None:
    """[(actor id, session arguments)] from per-actor profiles (cbl certs --actors N), whose
    certificates name the ids; None for one shared profile (or none), whose actors take
    ids from --id-prefix. The single --zenoh-config of a shared profile is made a plain
    path again for _zenoh_args."""
    from cbl_core.identity import profile_identity

    files = args.zenoh_config or []
    found = [profile_identity(f) for f in files]
    if not any(found):
        if len(files) > 1:
            raise CBLError("several --zenoh-config files are for per-actor identities (cbl certs --actors N); "
                           f"{files[0]} has a shared certificate: give it once")
        args.zenoh_config = files[0] if files else None
        return None
    if not all(found):
        raise CBLError(f"{files[found.index(None)]} has no per-actor certificate: give only per-actor profiles "
                       "(DIR/zenoh/actor-<i>.json5) or one shared one")
    for f, (role, ident) in zip(files, found):
        if role != "actor":
            raise CBLError(f"{f} is the {role} {ident}'s profile, not an actor's")
    ids = [ident for _, ident in found]
    if len(set(ids)) != len(ids):
        twice = sorted({i for i in ids if ids.count(i) > 1})
        raise CBLError(f"two --zenoh-config files speak for the same actor ({', '.join(twice)}): each actor "
                       "needs its own")
    if args.num is not None and args.num != len(ids):
        raise CBLError(f"--num {args.num} but {len(ids)} per-actor profiles: one actor runs per profile")
    if args.id_prefix:
        raise CBLError("--id-prefix does not apply with per-actor profiles: their certificates name the ids")
    return [(ident, {"config_file": f, **({"connect": [args.connect]} if args.connect else {})})
            for f, ident in zip(files, ids)]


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
def cmd_status(args) -> int:
    _need_connect(args)
    from cbl.run.status import query_status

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
