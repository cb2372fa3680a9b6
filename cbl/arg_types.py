"""The command line's argument types: each turns one value into what a command takes, or
raises argparse.ArgumentTypeError with the one-line reason (cbl/cli.py wires them)."""
from __future__ import annotations

import argparse
import math
import os

from cbl_core.names import MAX_SEED, METHODS, TASK_IDS as TASKS
from cbl_core.wire import MIN_MESSAGE_BYTES


def _finite_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"not a finite number: {text!r}")
    return v


def _seed(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"seed must be an integer, got {text!r}") from None
    if not 0 <= v <= MAX_SEED:
        raise argparse.ArgumentTypeError(f"seed must be in [0, {MAX_SEED}], got {v}")
    return v


def _int_at_least(lo: int):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"must be at least {lo}, got {v}")
        return v
    return parse


_positive_int, _nonneg_int = _int_at_least(1), _int_at_least(0)


def _task(text: str) -> str:
    if text not in TASKS:
        raise argparse.ArgumentTypeError(f"unknown task {text!r}; choose one of: {', '.join(TASKS)}")
    return text


def _float_list(text: str) -> list:
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one number")
    return values


def _positive_float(text: str) -> float:
    v = _finite_float(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return v


def _endpoint(text: str) -> str:
    """A Zenoh locator, e.g. tcp/127.0.0.1:7447 or tcp/[::1]:7447."""
    proto, _, addr = text.partition("/")
    host, _, port = addr.rpartition(":")
    if proto not in ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream") or not host:
        raise argparse.ArgumentTypeError(f"bad Zenoh endpoint {text!r} (expected e.g. tcp/127.0.0.1:7447)")
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(f"bad port in Zenoh endpoint {text!r}")
    return text


def _key_part(text: str) -> str:
    """A run id or actor id prefix: one chunk of a Zenoh key expression."""
    import re

    if not re.fullmatch(r"[A-Za-z0-9_.-]{1,64}", text):
        raise argparse.ArgumentTypeError(f"{text!r}: use 1-64 letters, digits, '_', '.' or '-'")
    return text


def _existing_file(text: str) -> str:
    if not os.path.isfile(text):
        raise argparse.ArgumentTypeError(f"no such file: {text}")
    return text


def _message_mb(text: str) -> int:
    v = _finite_float(text)
    if v * 2**20 < MIN_MESSAGE_BYTES:
        raise argparse.ArgumentTypeError(f"must be at least {MIN_MESSAGE_BYTES / 2**20:g} (an agent is 2.3 MB), got {text}")
    return int(v * 2**20)


def _method(text: str) -> str:
    if text not in METHODS:
        raise argparse.ArgumentTypeError(f"unknown method {text!r}; choose one of: {', '.join(METHODS)}")
    return text
