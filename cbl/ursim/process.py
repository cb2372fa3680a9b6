"""`cbl ursim` in a child process, for the studies and benches that drive it through the
genuine ur-rtde client (ur-rtde's blocking calls hold the GIL, so the emulator never runs
in the client's own process): start it, wait for its JSON ready line, and on close take
its final stats."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

from cbl_core.errors import CBLError

READY_S = 180.0  # s for `cbl ursim --task` to build its twin scene and listen


class EmulatorProcess:
    """`python -m cbl.ursim.cli --host HOST --json ARGS...` until `close()`; its stderr goes
    to `log_path` (or is discarded)."""

    def __init__(self, host: str, *args: str, log_path: Path | None = None, ready_s: float = READY_S):
        self.host = host
        if log_path is not None:
            Path(log_path).parent.mkdir(parents=True, exist_ok=True)
        self._log = open(log_path, "w") if log_path is not None else subprocess.DEVNULL
        self.proc = subprocess.Popen([sys.executable, "-m", "cbl.ursim.cli", "--host", host, *args, "--json"],
                                     stdout=subprocess.PIPE, stderr=self._log, text=True)
        end = time.monotonic() + ready_s
        line = ""
        while time.monotonic() < end and self.proc.poll() is None:
            line = self.proc.stdout.readline()
            if line.startswith("{") and json.loads(line).get("ready"):
                return
        self.close()
        raise CBLError(f"cbl ursim did not start on {host} (its log: {log_path}): {line.strip()[:200]}")

    def close(self) -> dict:
        """SIGTERM; the emulator's final stats (empty where it did not print them)."""
        stats = {}
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                out, _ = self.proc.communicate(timeout=30)
                last = [x for x in out.splitlines() if x.startswith("{")]
                stats = json.loads(last[-1]) if last else {}
            except (subprocess.TimeoutExpired, ValueError):
                self.proc.kill()
                self.proc.wait()
        if self._log is not subprocess.DEVNULL:
            self._log.close()
        return stats

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
