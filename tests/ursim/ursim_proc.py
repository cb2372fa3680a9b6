"""Helpers for tests that drive `cbl ursim` in its own process through the genuine ur-rtde
client: start the emulator (and wait for its JSON ready line), talk to its dashboard, kill
whatever was started whatever happens.

ur-rtde's pybind11 calls hold the GIL while they block, so the emulator must never run in
the test's own process (tests/ursim/test_ursim_protocol.py explains)."""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
ENV = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")

# A distinct loopback address per emulator: 127.0.0.40 and up, shifted by the pid so two
# sessions on one host rarely meet (each test takes the next one).
_next = [40 + (os.getpid() % 10) * 20]


def next_host() -> str:
    h = _next[0]
    _next[0] += 1
    return f"127.0.0.{40 + (h - 40) % 210}"


def die_with_parent() -> None:
    """In the child before exec: SIGKILL when the test process dies (even by a segfault of
    ur-rtde, which no fixture teardown survives)."""
    try:
        import ctypes
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except Exception:
        pass


def kill_tree(proc: subprocess.Popen | None, sig=signal.SIGKILL) -> None:
    """The process and its own children (the emulator's camera renderer): by process group."""
    if proc is None or proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        try:
            proc.send_signal(sig)
        except ProcessLookupError:
            pass
    try:
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        pass


def dash(host: str, *cmds, timeout=5.0):
    """The emulator's dashboard answers to `cmds` (one string for one command), over one connection."""
    with socket.create_connection((host, 29999), timeout=timeout) as s:
        f = s.makefile("rw")
        assert f.readline().strip() == "Connected: Universal Robots Dashboard Server"
        out = []
        for cmd in cmds:
            f.write(cmd + "\n")
            f.flush()
            out.append(f.readline().strip())
    return out if len(out) > 1 else out[0]


class Sim:
    """`python -m cbl.ursim.cli --host HOST --json ARGS...` in its own process group."""

    def __init__(self, *args, host=None, ready_timeout=30.0):
        self.host = host or next_host()
        self.args = args
        self.proc = subprocess.Popen([sys.executable, "-u", "-m", "cbl.ursim.cli", "--host", self.host, "--json", *args],
                                     cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
                                     start_new_session=True, preexec_fn=die_with_parent)
        self.stderr_lines: list = []
        self._err = threading.Thread(target=self._drain_stderr, daemon=True)
        self._err.start()
        self.final = None
        line = _readline(self.proc.stdout, ready_timeout)
        if not line:
            self.kill()
            raise AssertionError(f"ursim {args} never got ready: {''.join(self.stderr_lines)[-2000:]}")
        self.ready = json.loads(line)

    def _drain_stderr(self) -> None:
        for line in self.proc.stderr:
            self.stderr_lines.append(line)

    def dash(self, *cmds, timeout=5.0):
        return dash(self.host, *cmds, timeout=timeout)

    def stats(self) -> dict:
        return json.loads(self.dash("ursim stats"))

    def close(self) -> dict | None:
        """SIGTERM (the emulator prints its final stats), SIGKILL where that does not end it."""
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                out, _ = self.proc.communicate(timeout=10)
                lines = [x for x in out.strip().splitlines() if x.startswith("{")]
                self.final = json.loads(lines[-1]) if lines else None
            except (subprocess.TimeoutExpired, ValueError):
                pass
        self.kill()
        return self.final

    def kill(self) -> None:
        kill_tree(self.proc)


def _readline(stream, timeout: float) -> str:
    """One line from a pipe, or '' after `timeout` s (the emulator may hang while it builds)."""
    out = {}
    t = threading.Thread(target=lambda: out.setdefault("line", stream.readline()), daemon=True)
    t.start()
    t.join(timeout)
    return out.get("line", "")


def wait_for(pred, timeout=2.0, step=0.002) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return bool(pred())
