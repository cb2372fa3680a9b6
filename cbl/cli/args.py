"""What every command group of the CLI shares: the argument types (each turns one value into
what a command takes, or raises argparse.ArgumentTypeError with the one-line reason), the
one-line-error parser, the option groups several commands take, and the printer."""
from __future__ import annotations

import argparse
import json
import math
import os

from cbl_core.delivery import SPOOL_MESSAGES
from cbl_core.names import MAX_SEED, METHODS, SETTINGS, TASK_IDS as TASKS
from cbl_core.wire import BROADCAST_EVERY, MAX_MESSAGE_BYTES, MIN_MESSAGE_BYTES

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


def positive_float(text: str) -> float:
    v = finite_float(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return v


def endpoint(text: str) -> str:
    """A Zenoh locator, e.g. tcp/127.0.0.1:7447 or tcp/[::1]:7447."""
    proto, _, addr = text.partition("/")
    host, _, port = addr.rpartition(":")
    if proto not in ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream") or not host:
        raise argparse.ArgumentTypeError(f"bad Zenoh endpoint {text!r} (expected e.g. tcp/127.0.0.1:7447)")
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(f"bad port in Zenoh endpoint {text!r}")
    return text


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


# ----------------------------------------------------------------------------- option groups
def add_joiner(p) -> None:
    """What a process joining a live run needs: cbl actors, cbl status."""
    p.add_argument("--connect", type=endpoint, default=None, metavar="ENDPOINT",
                   help="the learner's or a router's endpoint (required unless --zenoh-config gives one)")
    p.add_argument("--run", type=key_part, default=None, help="run id (default: the only live run)")
    p.add_argument("--run-dir", default=None,
                   help="a run directory of this host: its endpoint.json gives --connect and --run")
    p.add_argument("--zenoh-config", type=existing_file, default=None, help=ZENOH_CONFIG_HELP)
    p.add_argument("--json", action="store_true")


def add_budgets(p) -> None:
    """A distributed run's budgets and its broadcast and evaluation (cbl train, cbl learner)."""
    p.add_argument("--budget-episodes", type=positive_int, default=None, help="stop after this many episodes")
    p.add_argument("--budget-updates", type=positive_int, default=None, help="stop after this many SAC updates")
    p.add_argument("--budget-seconds", type=positive_float, default=None, help="stop after this many seconds")
    p.add_argument("--broadcast-every", type=positive_int, default=BROADCAST_EVERY,
                   help=f"SAC updates between weight broadcasts (default {BROADCAST_EVERY}; fewer: less policy lag)")
    p.add_argument("--eval-episodes", type=nonneg_int, default=20,
                   help="evaluation ICs at the end (default 20; 0 skips it, e.g. on a host without Vulkan)")


def add_bounds(p, replay: bool = True, spool: bool = True) -> None:
    """The run's resource bounds (docs/reliability.md, "Bounds")."""
    if replay:
        p.add_argument("--replay-capacity", type=positive_int, default=None, metavar="N",
                       help="transitions the replay holds, the oldest overwritten past it (default: the method's, 100000)")
    if spool:
        p.add_argument("--spool-messages", type=positive_int, default=SPOOL_MESSAGES, metavar="N", help=(
            f"unacknowledged messages each actor keeps, the oldest dropped and counted past it (default {SPOOL_MESSAGES})"))
    p.add_argument("--max-message-mb", type=message_mb, default=None, metavar="MB",
                   help=f"larger incoming messages are counted and dropped (default {MAX_MESSAGE_BYTES / 2**20:g}, at least 4)")


def add_settings(p) -> None:
    p.add_argument("--settings", choices=SETTINGS, default=None,
                   help="project (default): this project's exploration, its tool check in both constraints, "
                   "constrained evaluation | paper: exploration as wide as the paper's (15 cm, 0.8 rad, no "
                   "action cost or mean pull), the paper's constraint in training only (docs/results.md)")
