"""The bridge's run log: every command and every refusal as one JSON line, flushed per line."""
from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path

import numpy as np

from cbl_core.errors import CBLError


class RunLog:
    """The run log: one JSON object per line (time, kind, pose, reason, ...), flushed per line."""

    def __init__(self, path):
        self.path, self._lock = Path(path), threading.Lock()
        self.counts = {}  # lines written, by kind
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "a", encoding="utf-8")
        except OSError as e:
            raise CBLError(f"cannot open the run log {self.path}: {e.strerror or e}") from None

    def write(self, kind: str, pose=None, reason=None, **extra) -> None:
        if pose is not None:  # NaN is not JSON: a non-finite coordinate is written as null
            pose = [float(x) if math.isfinite(x) else None for x in np.ravel(pose).astype(float)]
        line = json.dumps({"time": time.time(), "kind": kind, "pose": pose, "reason": reason, **extra})
        with self._lock:
            self.counts[kind] = self.counts.get(kind, 0) + 1
            if not self._file.closed:
                self._file.write(line + "\n")
                self._file.flush()

    def close(self) -> None:
        with self._lock:
            self._file.close()
