"""Polling until a condition holds: the project's one wait-until loop. The roles wait on
what cannot notify them (a message arriving over Zenoh, a process's files, a learner's
acks), so they look again every `poll_s` until a deadline."""
from __future__ import annotations

import time
from typing import Callable


def wait_until(ready: Callable[[], bool], timeout: float, poll_s: float = 0.02,
               on_poll: Callable[[], None] | None = None, check: Callable[[], None] | None = None) -> bool:
    """True as soon as `ready()`, False once `timeout` s have passed without it. Before each
    look, `on_poll()` (work the wait must keep doing, e.g. sending again) and, after a look
    that failed, `check()` (which raises to give up early, e.g. when a process ended)."""
    deadline = time.monotonic() + timeout
    while True:
        if on_poll is not None:
            on_poll()
        if ready():
            return True
        if check is not None:
            check()
        if time.monotonic() > deadline:
            return False
        time.sleep(poll_s)
