"""Where a live run listens: its default endpoint, RUN_DIR/endpoint.json (so that `cbl status
--run-dir` and `cbl actors --run-dir` find the run) and the run id a directory gives."""
from __future__ import annotations

import json
import re
import sys
from pathlib import Path

from cbl_core.atomic import atomic_write_text
from cbl_core.errors import CBLError

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
ENDPOINT_FILE = "endpoint.json"  # in RUN_DIR: where a live run listens, for cbl status / cbl actors --run-dir


def announce_endpoint(run: str, run_dir, listen: str | None, progress: bool = True) -> str:
    """The endpoint this run's learner listens on (cbl_core.zenoh_session.pick_listen_endpoint),
    written to RUN_DIR/endpoint.json so that `cbl status --run-dir` and `cbl actors
    --run-dir` find the run; said on stderr where the default was taken."""
    from cbl_core.zenoh_session import pick_listen_endpoint

    chosen = pick_listen_endpoint(listen or DEFAULT_LISTEN, explicit=listen is not None)
    if chosen != (listen or DEFAULT_LISTEN) and progress:
        print(f"{DEFAULT_LISTEN} is taken (another run?): run {run} listens on {chosen}", file=sys.stderr)
    connect = chosen.replace("0.0.0.0", "127.0.0.1")
    atomic_write_text(Path(run_dir) / ENDPOINT_FILE, json.dumps({"run": run, "listen": chosen, "connect": connect}))
    return chosen


def read_endpoint(run_dir) -> dict:
    """RUN_DIR/endpoint.json: {"run", "listen", "connect"}, or a one-line error."""
    p = Path(run_dir) / ENDPOINT_FILE
    try:
        d = json.loads(p.read_text())
        if not all(isinstance(d.get(k), str) for k in ("run", "listen", "connect")):
            raise ValueError
        return d
    except FileNotFoundError:
        raise CBLError(f"{p} not found: {run_dir} is not the directory of a distributed run") from None
    except (ValueError, OSError, AttributeError):
        raise CBLError(f"{p} is not a run's endpoint file (JSON with run, listen, connect)") from None


def run_id_for(run_dir) -> str:
    """A Zenoh-safe run id from the run directory's name."""
    name = re.sub(r"[^A-Za-z0-9_.-]", "-", Path(run_dir).resolve().name).strip("-.")
    return name or "run"
