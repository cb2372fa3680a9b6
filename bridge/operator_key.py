"""The operator's abort key on the bridge's terminal (as in HIL-SERL): one key stops the
robot at once, through the safety monitor."""
from __future__ import annotations

import contextlib
import os
import select
import sys
import termios
import threading
import tty
from typing import Protocol


class Abortable(Protocol):
    """What the key stops: the safety monitor (bridge.safety.SafetyMonitor)."""

    def abort(self, reason: str) -> None: ...


class OperatorKey:
    """The operator's abort key: 'q' or ESC on the terminal calls monitor.abort("operator").
    Watches stdin from a thread, in cbreak mode with a short select() timeout so it never
    blocks the bridge, and only when stdin is a terminal. Arrow keys start with ESC too
    and so also abort: on this key, a false stop is the cheap mistake."""

    KEYS = ("q", "Q", "\x1b")
    POLL = 0.05  # s between looks at the key and the stop flag

    def __init__(self, monitor: Abortable, keys=KEYS, stream=None):
        self.monitor, self.keys, self.stream = monitor, tuple(keys), stream
        self._thread, self._stop = None, threading.Event()

    def handle(self, ch: str) -> bool:
        """One character from the terminal; True when it aborted."""
        if ch in self.keys:
            self.monitor.abort("operator")
        return ch in self.keys

    def start(self) -> bool:
        """Start watching; False (and nothing started) when stdin is not a terminal."""
        try:
            fd = (self.stream if self.stream is not None else sys.stdin).fileno()
            saved = termios.tcgetattr(fd) if os.isatty(fd) else None
        except (AttributeError, OSError, ValueError, termios.error):
            saved = None
        if saved is None:
            return False
        tty.setcbreak(fd)  # before returning, so no key is lost to line buffering; Ctrl-C still works
        self._thread = threading.Thread(target=self._watch, args=(fd, saved), name="operator-key",
                                        daemon=True)
        self._thread.start()
        return True

    def _watch(self, fd: int, saved) -> None:
        try:
            while not self._stop.is_set():
                if select.select([fd], [], [], self.POLL)[0]:
                    if any(map(self.handle, os.read(fd, 32).decode(errors="ignore"))):
                        return
        except OSError:  # the terminal went away: nothing left to watch
            pass
        finally:
            with contextlib.suppress(termios.error, OSError):
                termios.tcsetattr(fd, termios.TCSADRAIN, saved)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
