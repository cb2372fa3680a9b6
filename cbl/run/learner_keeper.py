"""The learner child of `cbl train`, kept running: the launcher supervises its learner as
the actor supervisor does its actors.

A learner that dies (a signal, the OOM killer, a crash without its own one-line reason)
is started again after a backoff (1, 2, 4 ... 30 s for failures in a row; back to 1 s
after a minute's run), from the newest checkpoint `RUN_DIR/policy.pt` when one was written
and from scratch otherwise, at most `MAX_RESTARTS` times in a row. The actors keep acting
meanwhile with the weights they hold, and keep every transitions message in their spools
until a checkpoint holds it (cbl_core.delivery), so a restart loses only the updates since
the last checkpoint (`learner.training_loop.CHECKPOINT_EVERY`), no transition, and stores
none twice.

A learner that fails with a reason of its own (its `.learner-error` file: a bad config, a
corrupt checkpoint) or is interrupted (Ctrl-C) is not restarted: it would fail again.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

from actors.supervisor import STABLE_AFTER, backoff_s
from cbl_core.atomic import atomic_write_text

MAX_RESTARTS = 5  # in a row (a learner that ran a minute starts the count again)
INTERRUPTED = 130  # the learner's exit code on Ctrl-C


class LearnerKeeper:
    """`start()` once, then `poll()` until it says the learner is finished."""

    def __init__(self, ctx, target, kwargs: dict, run_dir, log=lambda m: None, max_restarts: int = MAX_RESTARTS):
        self.ctx, self.target, self.kwargs, self.log = ctx, target, dict(kwargs), log
        self.run_dir, self.max_restarts = Path(run_dir), max_restarts
        self.error_file = Path(kwargs["error_file"])
        self.proc = None
        self.restarts = 0
        self.failures = 0  # in a row
        self.failure: str | None = None  # why it is finished without success, once it is
        self._started = self._restart_at = None
        self.finished = False

    def start(self) -> None:
        self.proc = self.ctx.Process(target=self.target, name="learner", kwargs=self.kwargs)
        self.proc.start()
        self._started = time.monotonic()
        # which process is the learner, for operators (and the fault-injection suite)
        atomic_write_text(self.run_dir / "learner.json", json.dumps({"pid": self.proc.pid, "restarts": self.restarts}))

    def alive(self) -> bool:
        """The learner runs, or will again: what the actors wait for."""
        return not self.finished

    def poll(self) -> bool:
        """True once the learner is finished: its budget reached (`failure` None) or given
        up on (`failure` says why). Restarts it where it died."""
        if self.finished:
            return True
        now = time.monotonic()
        if self._restart_at is not None:
            if now >= self._restart_at:
                self._restart_at = None
                resume = (self.run_dir / "policy.pt").exists()
                self.kwargs["resume"] = resume
                self.kwargs["append_metrics"] = True  # from scratch too: the rows before it stay
                self.restarts += 1
                self.log(f"restarting the learner ({self.restarts} restart{'s' * (self.restarts > 1)}) "
                         + ("from its newest checkpoint" if resume else "from scratch (no checkpoint yet)"))
                self.start()
            return False
        if self.proc.is_alive():
            return False
        code = self.proc.exitcode
        if code == 0:
            self.finished = True
        elif self.error_file.exists() or code == INTERRUPTED:
            self.failure = (self.error_file.read_text().strip() if self.error_file.exists()
                            else "interrupted")
            self.error_file.unlink(missing_ok=True)
            self.finished = True
        elif self.failures >= self.max_restarts and now - self._started < STABLE_AFTER:
            self.failure = f"exit code {code}, after {self.restarts} restarts ({self.max_restarts} in a row)"
            self.finished = True
        else:
            self.failures = self.failures + 1 if now - self._started < STABLE_AFTER else 1
            self._restart_at = now + backoff_s(self.failures)
            self.log(f"the learner died (exit code {code}); restarting it in {self._restart_at - now:.0f} s")
        return self.finished

    def stop(self, timeout: float = 120.0) -> None:
        """Wait for a learner that is stopping, and terminate one that does not."""
        if self.proc is None:
            return
        self.proc.join(timeout=timeout)
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(timeout=10)
