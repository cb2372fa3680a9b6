"""What every command group of the CLI shares: the argument types (each turns one value into
what a command takes, or raises argparse.ArgumentTypeError with the one-line reason), the
one-line-error parser, the option groups several commands take, and the printer."""
from __future__ import annotations

import argparse
import json
import math
import os

from cbl_core.names import MAX_SEED, METHODS, SETTINGS, TASK_IDS as TASKS
from cbl_core.wire import MAX_MESSAGE_BYTES, MIN_MESSAGE_BYTES

TASK_HELP = " | ".join(TASKS)
METHOD_HELP = " | ".join(METHODS)
LISTEN_HELP = "Zenoh endpoint the learner listens on (default tcp/127.0.0.1:7447; tcp/0.0.0.0:7447 for other hosts)"
ZENOH_CONFIG_HELP = "a Zenoh JSON5 config file (deploy/zenoh/*.json5); the endpoint options override it"


def finite_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"not a finite number: {text!r}")
    return v


def seed(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"seed must be an integer, got {text!r}") from None
    if not 0 <= v <= MAX_SEED:
        raise argparse.ArgumentTypeError(f"seed must be in [0, {MAX_SEED}], got {v}")
    return v


def int_at_least(lo: int):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"must be at least {lo}, got {v}")
        return v
    return parse


positive_int, nonneg_int = int_at_least(1), int_at_least(0)


def task(text: str) -> str:
    if text not in TASKS:
        raise argparse.ArgumentTypeError(f"unknown task {text!r}; choose one of: {', '.join(TASKS)}")
    return text


def float_list(text: str) -> list:
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one number")
    return values


def actor_counts(text: str) -> list:
    try:
        values = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated actor counts, got {text!r}") from None
    if not values or min(values) < 1 or max(values) > 4096:
        raise argparse.ArgumentTypeError(f"actor counts must be 1 to 4096, got {text!r}")
    return sorted(set(values))


def scale_routes(text: str) -> list:
    values = [x.strip() for x in text.split(",") if x.strip()]
    if not values or any(v not in ("direct", "router") for v in values):
        raise argparse.ArgumentTypeError(f"expected direct, router or both, got {text!r}")
    return list(dict.fromkeys(values))


def positive_float(text: str) -> float:
    v = finite_float(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return v


def endpoint(text: str) -> str:
    """A Zenoh locator, e.g. tcp/127.0.0.1:7447 or tcp/[::1]:7447."""
    from cbl_core.errors import CBLError
    from cbl_core.run_config import check_endpoint

    try:
        return check_endpoint(text)
    except CBLError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def key_part(text: str) -> str:
    """A run id or actor id prefix: one chunk of a Zenoh key expression."""
    import re

    if not re.fullmatch(r"[A-Za-z0-9_.-]{1,64}", text):
        raise argparse.ArgumentTypeError(f"{text!r}: use 1-64 letters, digits, '_', '.' or '-'")
    return text


def existing_file(text: str) -> str:
    if not os.path.isfile(text):
        raise argparse.ArgumentTypeError(f"no such file: {text}")
    return text


def message_mb(text: str) -> int:
    v = finite_float(text)
    if v * 2**20 < MIN_MESSAGE_BYTES:
        raise argparse.ArgumentTypeError(f"must be at least {MIN_MESSAGE_BYTES / 2**20:g} (an agent is 2.3 MB), got {text}")
    return int(v * 2**20)


def method(text: str) -> str:
    if text not in METHODS:
        raise argparse.ArgumentTypeError(f"unknown method {text!r}; choose one of: {', '.join(METHODS)}")
    return text


# ----------------------------------------------------------------------------- parser and printer
class Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (the usage is in --help)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def print_result(obj, as_json: bool, human: str) -> None:
    """A command's result: JSON with --json, else one human sentence (or table)."""
    print(json.dumps(obj) if as_json else human)


# ----------------------------------------------------------------------------- run settings
# The flag of each RunConfig field (cbl_core/run_config.py): its help and default come from
# there, so that a setting is written once.
RUN_FLAGS = {
    "task": ("--task", {"type": task, "metavar": "TASK"}),
    "method": ("--method", {"type": method, "metavar": "METHOD"}),
    "run_dir": ("--run-dir", {}),
    "seed": ("--seed", {"type": seed}),
    "settings": ("--settings", {"choices": SETTINGS}),
    "local": ("--local", {"action": "store_true"}),
    "episodes": ("--episodes", {"type": positive_int}),
    "actors": ("--actors", {"type": positive_int}),
    "budget_episodes": ("--budget-episodes", {"type": positive_int}),
    "budget_updates": ("--budget-updates", {"type": positive_int}),
    "budget_seconds": ("--budget-seconds", {"type": positive_float}),
    "broadcast_every": ("--broadcast-every", {"type": positive_int}),
    "eval_episodes": ("--eval-episodes", {"type": nonneg_int}),
    "replay_capacity": ("--replay-capacity", {"type": positive_int, "metavar": "N"}),
    "spool_messages": ("--spool-messages", {"type": positive_int, "metavar": "N"}),
    "max_message_bytes": ("--max-message-mb", {"type": message_mb, "metavar": "MB"}),
    "max_messages_per_s": ("--max-messages-per-s", {"type": positive_float, "metavar": "N"}),
    "listen": ("--listen", {"type": endpoint}),
}


def add_run_options(p, names, from_config: bool = True) -> None:
    """Flags for these RunConfig fields. `from_config` (cbl train, cbl learner): a flag not
    given is absent from the namespace, so a run file's value stands, and `--config` and
    `--print-config` come with them; else (cbl actors, cbl bridge) it defaults as the
    field does."""
    import dataclasses

    from cbl_core.run_config import RunConfig, field_docs

    docs, defaults = field_docs(), {f.name: f.default for f in dataclasses.fields(RunConfig)}
    for name in names:
        flag, kw = RUN_FLAGS[name]
        d = defaults[name]
        shown = "" if d is None or isinstance(d, bool) else f" (default {d})"
        if name == "max_message_bytes":
            shown = f" (in MiB here: default {MAX_MESSAGE_BYTES / 2**20:g}, at least {MIN_MESSAGE_BYTES / 2**20:g})"
        p.add_argument(flag, dest=name, default=argparse.SUPPRESS if from_config else d,
                       help=docs[name].replace("%", "%%") + shown, **kw)
    if from_config:
        p.add_argument("--config", type=existing_file, default=None, metavar="RUN.toml",
                       help="the run's settings from a TOML file (the keys --print-config prints); flags given override it")
        p.add_argument("--print-config", action="store_true",
                       help="print the resolved settings as TOML (a --config file) and exit")


def run_config_from(args) -> tuple:
    """(RunConfig, the names set explicitly) from `--config` and the flags given over it."""
    from cbl_core.run_config import RunConfig, read_toml

    given = {n: getattr(args, n) for n in RUN_FLAGS if hasattr(args, n)}
    if getattr(args, "config", None):
        data = read_toml(args.config)
        return RunConfig.from_dict({**data, **given}, args.config), set(data) | set(given)
    return RunConfig.from_dict(given, "the flags"), set(given)


# ----------------------------------------------------------------------------- option groups
def add_joiner(p, profiles: bool = False) -> None:
    """What a process joining a live run needs: cbl actors, cbl status. `profiles`: the
    command takes one --zenoh-config per process (cbl actors, per-actor identities)."""
    p.add_argument("--connect", type=endpoint, default=None, metavar="ENDPOINT",
                   help="the learner's or a router's endpoint (required unless --zenoh-config gives one)")
    p.add_argument("--run", type=key_part, default=None, help="run id (default: the only live run)")
    p.add_argument("--run-dir", default=None,
                   help="a run directory of this host: its endpoint.json gives --connect and --run")
    if profiles:
        p.add_argument("--zenoh-config", type=existing_file, action="append", default=None, metavar="FILE",
                       help=ZENOH_CONFIG_HELP + "; repeat it with one per-actor profile per actor (cbl certs "
                       "--actors N writes DIR/zenoh/actor-<i>.json5): each actor then speaks as its "
                       "certificate's id, actor<i>")
    else:
        p.add_argument("--zenoh-config", type=existing_file, default=None, help=ZENOH_CONFIG_HELP)
    p.add_argument("--json", action="store_true")
