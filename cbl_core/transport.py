"""The two transports the roles talk over: Zenoh between processes and hosts, and an
in-process bus for one-process training (`cbl train --local`, Sample Factory's "serial
mode"). The learner and the actor are written once against `Transport`; what travels is
the same encoded wire message (cbl_core.wire) on both, so the two paths cannot drift.

The interface is the part of Zenoh the roles use:
- `publisher(key, reliable)` returns a `put(payload)` function (reliable: BLOCK
  congestion control, else DROP);
- `subscribe(key_expr, callback)` calls `callback(key, payload)` for every matching put;
- `serve(key, reply)` answers queries on `key` with `reply()` (a queryable);
- `query(key, timeout)` returns the payloads of the replies;
- `token(key)` declares a liveliness token (a no-op in process: nobody watches it);
- `close()`.

The in-process bus delivers synchronously, in the caller's thread: a put returns after
every subscriber has run. Key expressions match Zenoh's way for what the roles use: `*`
is one chunk, `**` any number of chunks.
"""
from __future__ import annotations

from typing import Callable, Protocol

Callback = Callable[[str, bytes], None]


class Transport(Protocol):
    def publisher(self, key: str, reliable: bool = True) -> Callable[[bytes], None]: ...
    def subscribe(self, key_expr: str, callback: Callback) -> None: ...
    def serve(self, key: str, reply: Callable[[], bytes]) -> None: ...
    def query(self, key: str, timeout: float = 5.0) -> list: ...
    def token(self, key: str) -> None: ...
    def close(self) -> None: ...


def key_matches(key_expr: str, key: str) -> bool:
    """Whether the concrete `key` is in `key_expr` (chunks split on '/')."""
    def match(e: list, k: list) -> bool:
        if not e:
            return not k
        if e[0] == "**":
            return any(match(e[1:], k[i:]) for i in range(len(k) + 1))
        return bool(k) and (e[0] == "*" or e[0] == k[0]) and match(e[1:], k[1:])
    return match(key_expr.split("/"), key.split("/"))


class InProcessTransport:
    """A synchronous bus inside one process."""

    def __init__(self):
        self._subs: list = []
        self._queryables: dict = {}

    def publisher(self, key: str, reliable: bool = True):
        def put(payload: bytes) -> None:
            for expr, cb in list(self._subs):
                if key_matches(expr, key):
                    cb(key, payload)
        return put

    def subscribe(self, key_expr: str, callback: Callback) -> None:
        self._subs.append((key_expr, callback))

    def serve(self, key: str, reply: Callable[[], bytes]) -> None:
        self._queryables[key] = reply

    def query(self, key: str, timeout: float = 5.0) -> list:
        return [reply() for k, reply in list(self._queryables.items()) if key_matches(key, k)]

    def token(self, key: str) -> None:
        pass

    def close(self) -> None:
        self._subs.clear()
        self._queryables.clear()


class ZenohTransport:
    """`Transport` over one Zenoh session, opened from `open_session`'s arguments."""

    def __init__(self, **zenoh_args):
        from .zenoh_session import open_session

        self.session = open_session(**zenoh_args)
        self._declared: list = []

    def publisher(self, key: str, reliable: bool = True):
        import zenoh

        cc = zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP
        pub = self.session.declare_publisher(key, congestion_control=cc)
        self._declared.append(pub)
        return pub.put

    def subscribe(self, key_expr: str, callback: Callback) -> None:
        self._declared.append(self.session.declare_subscriber(
            key_expr, lambda s: callback(str(s.key_expr), s.payload.to_bytes())))

    def serve(self, key: str, reply: Callable[[], bytes]) -> None:
        self._declared.append(self.session.declare_queryable(key, lambda q: q.reply(key, reply())))

    def query(self, key: str, timeout: float = 5.0) -> list:
        return [r.ok.payload.to_bytes() for r in self.session.get(key, timeout=timeout) if r.ok is not None]

    def token(self, key: str) -> None:
        self._declared.append(self.session.liveliness().declare_token(key))

    def close(self) -> None:
        for d in reversed(self._declared):
            try:
                d.undeclare()
            except Exception:  # noqa: BLE001 - closing: a session already gone has nothing to undeclare
                pass
        self._declared.clear()
        self.session.close()


def as_transport(link) -> Transport:
    """A transport from a transport, or from `open_session` arguments (a dict)."""
    return ZenohTransport(**link) if isinstance(link, dict) else link
