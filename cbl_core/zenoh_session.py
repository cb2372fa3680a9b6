"""Opening Zenoh sessions the way every cbl role does: peer mode (or router), explicit
endpoints, multicast scouting off so runs on one machine never find each other by accident."""
from __future__ import annotations

import json

from .errors import CBLError


def zenoh_config(mode: str | None = None, listen: list[str] | None = None, connect: list[str] | None = None,
                 config_file: str | None = None):
    import zenoh

    if config_file:
        try:
            cfg = zenoh.Config.from_file(config_file)
        except Exception as e:  # zenoh raises its own error type for bad files
            raise CBLError(f"bad Zenoh config {config_file}: {_one_line(e)}") from None
    else:
        cfg = zenoh.Config()
        cfg.insert_json5("scouting/multicast/enabled", "false")
    if mode or not config_file:  # a config file's own mode stands unless one is asked for
        cfg.insert_json5("mode", json.dumps(mode or "peer"))
    for name, eps in (("listen", listen), ("connect", connect)):
        if eps:
            for e in eps:
                if not isinstance(e, str) or "/" not in e:
                    raise CBLError(f"bad Zenoh endpoint {e!r} (expected e.g. tcp/127.0.0.1:7447)")
            cfg.insert_json5(f"{name}/endpoints", json.dumps(list(eps)))
    return cfg


def open_session(**kwargs):
    import zenoh

    try:
        return zenoh.open(zenoh_config(**kwargs))
    except CBLError:
        raise
    except Exception as e:
        raise CBLError(f"cannot open a Zenoh session ({kwargs}): {_one_line(e)}") from None


def _one_line(e: Exception) -> str:
    return " ".join(str(e).split())[:300]


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nobody listens on right now (for benchmarks and tests on loopback)."""
    import socket

    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def free_local_endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"
