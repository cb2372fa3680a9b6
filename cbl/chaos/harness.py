"""The fault-injection suite's instruments: a real `cbl train` (or `cbl learner` and
`cbl actors`) in its own process group, and the delivery audit of what it left.

`TrainRun` starts the command with a small, fast configuration (SAC-GMM on the simple
push, two actors, a time budget, no final evaluation), finds its learner and actor
processes from RUN_DIR/learner.json and RUN_DIR/actors.json, and always ends: `wait`
kills the whole process group past its deadline.

`delivery_audit` compares what every actor sent (its delivery record, written when it
stops: RUN_DIR/deliveries/<actor id>.json) with what the final checkpoint holds:
- `lost`: messages an actor sent that the checkpoint's ledger does not count as stored;
- `duplicated`: rows stored more than once in the replay (every row is unique: its
  observation and sampled action are continuous);
- `rows_sent` against `replay_rows`: with no actor killed, equal when nothing is lost
  or doubled.
"""
from __future__ import annotations

import json
import os
import signal
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from cbl_core.waiting import wait_until

TASK, METHOD = "CBL-CubePushSimple-v0", "sac-gmm"


def cbl_command() -> list:
    return [sys.executable, "-m", "cbl"]


class TrainRun:
    """One role command in its own session (so a case can signal its whole group)."""

    def __init__(self, run_dir, args: list, log_name: str = "train.log", prefix: list | None = None, env=None):
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.log_path = self.run_dir / log_name
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen((prefix or []) + cbl_command() + args, stdout=subprocess.PIPE,
                                     stderr=self._log, start_new_session=True, text=True,
                                     env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})})
        self.stdout = ""

    @classmethod
    def train(cls, run_dir, seconds: float, endpoint: str, actors: int = 2, extra: list | None = None):
        return cls(run_dir, ["train", "--task", TASK, "--method", METHOD, "--actors", str(actors),
                             "--budget-seconds", str(seconds), "--eval-episodes", "0", "--listen", endpoint,
                             "--run-dir", str(run_dir), "--json"] + (extra or []))

    def learner_pid(self) -> int | None:
        try:
            return int(json.loads((self.run_dir / "learner.json").read_text())["pid"])
        except (OSError, ValueError, KeyError):
            return None

    def actor_pids(self) -> dict:
        try:
            return {a: int(p) for a, p in json.loads((self.run_dir / "actors.json").read_text()).items()}
        except (OSError, ValueError):
            return {}

    def episodes(self) -> int:
        """Episodes in the newest metrics row (0 before the first)."""
        try:
            lines = (self.run_dir / "metrics.csv").read_text().strip().splitlines()
            head, last = lines[0].split(","), lines[-1].split(",")
            return int(float(last[head.index("episodes")])) if len(lines) > 1 else 0
        except (OSError, ValueError, IndexError):
            return 0

    def wait_until(self, ready, timeout: float, what: str) -> None:
        def ended() -> None:
            if self.proc.poll() is not None:
                raise RuntimeError(f"{what}: the run ended first (exit code {self.proc.returncode}); "
                                   f"see {self.log_path}")

        if not wait_until(ready, timeout, poll_s=0.2, check=ended):
            raise RuntimeError(f"{what}: not within {timeout:.0f} s; see {self.log_path}")

    def running(self) -> bool:
        return self.proc.poll() is None

    def wait(self, timeout: float) -> int:
        """The exit code; past `timeout` the whole group is killed (and -9 returned)."""
        try:
            self.stdout, _ = self.proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            self.stdout, _ = self.proc.communicate()
            return -9
        finally:
            self._log.close()
        return self.proc.returncode

    def kill(self) -> None:
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass

    def tail(self, lines: int = 5) -> str:
        try:
            return " | ".join(self.log_path.read_text().strip().splitlines()[-lines:])
        except OSError:
            return ""


def signal_pid(pid: int | None, sig) -> bool:
    if pid is None:
        return False
    try:
        os.kill(pid, sig)
        return True
    except ProcessLookupError:
        return False


def delivery_audit_or_error(run_dir) -> dict:
    """`delivery_audit`, or {"error": ...} where it cannot be made: a case reports, it
    does not raise."""
    try:
        return delivery_audit(run_dir)
    except Exception as e:  # noqa: BLE001 - whatever the fault left behind
        return {"error": f"{e.__class__.__name__}: {e}"}


def split_delivery_audit(run_dir) -> dict:
    """`delivery_audit_or_error` of a run whose learner and actors ran apart (a learner
    and `cbl actors` each with a folder of its own: RUN_DIR/learner, RUN_DIR/actors): the
    actors' records are joined to the learner's first."""
    run_dir = Path(run_dir)
    (run_dir / "learner" / "deliveries").mkdir(parents=True, exist_ok=True)
    for f in (run_dir / "actors" / "deliveries").glob("*.json"):
        shutil.copy(f, run_dir / "learner" / "deliveries" / f.name)
    return delivery_audit_or_error(run_dir / "learner")


def delivery_audit(run_dir) -> dict:
    """What the actors sent against what the final checkpoint stored (module docstring)."""
    from cbl_core.checkpoint import load_checkpoint

    run_dir = Path(run_dir)
    data = load_checkpoint(run_dir / "policy.pt")
    snap = data.get("deliveries", {})
    stored, streams = snap.get("stored", {}), snap.get("streams", {})
    records = []
    for f in sorted((run_dir / "deliveries").glob("*.json")):
        try:
            records.append(json.loads(f.read_text()))
        except (OSError, ValueError):
            pass
    replay = data["replay"]
    n = int(replay["size"])
    cols = [np.asarray(replay[k].numpy(), np.float64).reshape(n, -1)
            for k in ("obs", "actions", "rewards", "next_obs", "dones")]
    rows = np.concatenate(cols, axis=1) if n else np.zeros((0, 1))
    return {"actors_recorded": len(records), "actors_stored": len(stored),
            "messages_sent": sum(r["sent"] for r in records),
            "messages_stored": sum(s + 1 for s in stored.values()),
            "lost": sum(max(0, r["sent"] - 1 - (stored.get(r["actor_id"], -1)
                                                if streams.get(r["actor_id"]) == r["stream"] else -1))
                        for r in records),
            "duplicated": int(n - len(np.unique(rows, axis=0))) if n else 0,
            "rows_sent": sum(r.get("rows", 0) for r in records), "replay_rows": int(replay["inserted"]),
            "replay_finite": bool(np.isfinite(rows).all()),
            "spool_dropped": sum(r["dropped"] for r in records), "resent": sum(r["resent"] for r in records),
            "duplicates_dropped": int(data["counters"].get("duplicates", 0))}
