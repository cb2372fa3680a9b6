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
        raise CBLError(explain_zenoh_error(e, kwargs)) from None


def explain_zenoh_error(e: Exception, kwargs: dict) -> str:
    """One line for a failed zenoh.open: what went wrong, at which endpoint, what to do."""
    text = _one_line(e)
    listen = ", ".join(kwargs.get("listen") or [])
    connect = ", ".join(kwargs.get("connect") or [])
    if "Address already in use" in text or "os error 98" in text:
        return (f"Zenoh cannot listen on {listen or 'its endpoint'}: the address is taken (another run or "
                f"process listens there); choose another port with --listen, or stop the other run")
    if "Connection refused" in text or "Unable to connect" in text or "os error 111" in text:
        return (f"Zenoh cannot connect to {connect or 'its endpoint'}: nothing listens there; start the learner "
                f"(or cbl router) first, or check --connect")
    if "Cannot assign requested address" in text or "os error 99" in text:
        return f"Zenoh cannot listen on {listen}: this host has no such address; use tcp/0.0.0.0:PORT or one of its own"
    where = f" (listen {listen or '-'}, connect {connect or '-'}, config {kwargs.get('config_file') or '-'})"
    return f"Zenoh could not open a session{where}: {text[:200]}; check the endpoints and the --zenoh-config file"


def tcp_endpoint_free(endpoint: str) -> bool:
    """Whether nobody listens on a tcp/HOST:PORT endpoint now (other kinds: assumed free)."""
    import socket

    if not endpoint.startswith("tcp/") or ":" not in endpoint:
        return True
    host, _, port = endpoint[4:].rpartition(":")
    try:
        with socket.socket() as s:
            # as a listener would bind: a port left in TIME_WAIT by a finished run is free
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((host.strip("[]"), int(port)))
        return True
    except (OSError, ValueError):
        return False


def pick_listen_endpoint(endpoint: str, explicit: bool) -> str:
    """The endpoint a learner listens on: `endpoint` where it is free; where it is taken, a
    free port on the same address if the user did not ask for this one, else a one-line
    error naming --listen."""
    if tcp_endpoint_free(endpoint):
        return endpoint
    if explicit:
        raise CBLError(f"--listen {endpoint}: the address is taken (another run or process listens there); "
                       f"give another port, or leave --listen out to take a free one")
    host = endpoint[4:].rpartition(":")[0]
    return f"tcp/{host}:{free_port(host.strip('[]'))}"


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
