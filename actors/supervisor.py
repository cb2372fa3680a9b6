"""The actor supervisor: `cbl actors`, and the actor side of `cbl train`.

It asks the learner for the run's `run_config` (waiting until a learner answers), starts
`num` actor processes with the `spawn` start method and keeps them running:
- an actor whose process exits, whose liveliness token `cbl/<run>/alive/actor/<id>` is
  lost while its process still runs (a hung actor; judged only while the learner answers
  the supervisor's `status` queries, so a cut link or a learner restart leaves the actors
  acting into their spools), or whose token does not
  appear within `startup_timeout` seconds, is killed if need be and restarted after a
  backoff (1, 2, 4 ... 30 s for failures in a row; back to 1 s after a minute's run)
  under a new id (`<id>r<n>`) and seed;
- the learner's presence is taken from its answers, which under the secured profile only
  the learner's certificate may give, never from its liveliness token alone, which a
  stolen certificate might declare on an open network; the token's loss still counts at
  once, as a cut link's first sign;
- with per-process identities (`cbl certs --actors N`), each actor opens its session with
  its own profile and speaks as that profile's id (`profiles`); the supervisor's own
  session is the first's.
- restarts are counted and published as `supervisor_stats` every second, so the learner's
  metrics carry them;
- the first actor of each supervisor validates (see actors/actor_process.py).
It stops on the learner's `control` `stop`, when `should_stop()` says so, or on Ctrl-C,
and then stops its actors.
"""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import threading
import time
from pathlib import Path

from cbl_core import wire
from cbl_core.atomic import atomic_write_text
from cbl_core.delivery import DRAIN_TIMEOUT, SPOOL_MESSAGES
from cbl_core.errors import CBLError
from cbl_core.zenoh_session import open_session

from .actor_process import actor_main  # light at import: the heavy imports happen in the child

STARTUP_TIMEOUT = 180.0  # s: building the env (and loading the HAP cache) takes ~10 s here
STABLE_AFTER = 60.0  # s: an actor that ran this long before failing restarts after 1 s again
LINK_GRACE = 5.0  # s of the learner answering before missing actor tokens count
LEARNER_POLL_S = 1.0  # s between the supervisor's status queries
LEARNER_ANSWER_S = 2.0  # s a status query waits for the learner's answer
# s an actor has, once the run stops, to end its episode, drain its spool (at most
# DRAIN_TIMEOUT) and write its delivery record before it is killed
STOP_GRACE_S = DRAIN_TIMEOUT + 7.0


def backoff_s(failures: int) -> float:
    """Seconds before restarting an actor after `failures` failures in a row (>= 1)."""
    return min(30.0, 2.0 ** (min(max(failures, 1), 6) - 1))


def discover_runs(session, timeout: float = 2.0) -> list[str]:
    """Runs whose learner is alive, from its liveliness token."""
    runs = set()
    for reply in session.liveliness().get(wire.key("*", "alive", "learner"), timeout=timeout):
        if reply.ok is not None:
            runs.add(str(reply.ok.key_expr).split("/")[1])
    return sorted(runs)


def fetch_run_config(session, run: str | None, wait: float = 60.0, abort=lambda: False) -> tuple[str, dict]:
    """(run, run_config) from the learner's queryable; `run=None` picks the only live run.
    Waits up to `wait` s for a learner to answer, or until `abort()` is true."""
    deadline = time.monotonic() + wait
    rejects = wire.RejectCounter()
    while True:
        runs = [run] if run else discover_runs(session)
        if len(runs) > 1:
            raise CBLError(f"several runs are live ({', '.join(runs)}); choose one with --run")
        if runs:
            for reply in session.get(wire.key(runs[0], "run_config"), timeout=5.0):
                if reply.ok is not None:
                    m = rejects.decode(reply.ok.payload.to_bytes(), "run_config", "learner")
                    if m is not None:
                        cfg = dict(m.fields)
                        cfg.pop("run")
                        return runs[0], cfg
        if abort():
            raise CBLError("the learner stopped before it served the run's configuration")
        if time.monotonic() > deadline:
            what = f"run {run}" if run else "any run"
            raise CBLError(f"no learner answered for {what} within {wait:.0f} s (is cbl learner running "
                           "and reachable at the --connect endpoint?)")
        time.sleep(0.5)


class ActorSupervisor:
    def __init__(self, zenoh_args: dict, num: int, run: str | None = None, id_prefix: str = "actor",
                 base_seed: int = 0, run_dir=None, supervisor_id: str | None = None,
                 wait_for_learner: float = 120.0, startup_timeout: float = STARTUP_TIMEOUT,
                 abort=lambda: False, spool_messages: int = SPOOL_MESSAGES, max_message_bytes: int | None = None,
                 profiles: list | None = None, link_grace: float = LINK_GRACE):
        """`spool_messages` and `max_message_bytes`: each actor's bounds (Actor). `profiles`:
        [(actor id, session arguments)] of per-process identities, one actor each (then
        `num` is their number and `id_prefix` unused); without, actor i is `<id_prefix><i>`
        on `zenoh_args`. `link_grace`: seconds of the learner answering before missing actor
        tokens count."""
        if profiles is not None:
            num = len(profiles)
        if num < 1:
            raise CBLError(f"--num must be at least 1, got {num}")
        self.zenoh_args, self.num, self.id_prefix, self.base_seed = zenoh_args, num, id_prefix, base_seed
        self.slots = list(profiles) if profiles is not None else [(f"{id_prefix}{i}", zenoh_args) for i in range(num)]
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self.supervisor_id = supervisor_id or f"{id_prefix}-sup"
        self.startup_timeout, self.link_grace = startup_timeout, link_grace
        self.bounds = {"spool_messages": spool_messages, "max_message_bytes": max_message_bytes}
        self.session = open_session(**zenoh_args)
        try:
            self.run, self.run_config = fetch_run_config(self.session, run, wait_for_learner, abort)
        except BaseException:
            self.session.close()
            raise
        self.restarts = 0
        self._alive: set = set()
        self._lost: set = set()
        self._learner_since = None  # monotonic time since which the learner answers; None: it does not
        self._lock = threading.Lock()
        self.stopped = threading.Event()
        self._rejects = wire.RejectCounter()
        self._subs = [
            self.session.liveliness().declare_subscriber(
                wire.key(self.run, "alive", "actor", "*"), self._on_liveliness, history=True),
            self.session.liveliness().declare_subscriber(
                wire.key(self.run, "alive", "learner"), self._on_learner_liveliness, history=True),
            self.session.declare_subscriber(wire.key(self.run, "control"), self._on_control)]
        self._stats_pub = self.session.declare_publisher(wire.key(self.run, "stats", "supervisor",
                                                                  self.supervisor_id))
        self._ctx = mp.get_context("spawn")
        self._watcher = threading.Thread(target=self._watch_learner, name="learner-watch", daemon=True)
        self._watcher.start()

    def _on_liveliness(self, sample):
        import zenoh

        aid = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(aid)
                self._lost.discard(aid)  # back after a cut link
            else:
                self._alive.discard(aid)
                self._lost.add(aid)

    def _on_learner_liveliness(self, sample):
        import zenoh

        if sample.kind != zenoh.SampleKind.PUT:  # a token's loss is trusted at once; its presence is not
            with self._lock:
                self._learner_since = None

    def learner_answers(self) -> bool:
        """Whether the run's learner answers a `status` query now: a well-formed status of
        this run, which only the learner's certificate may give under the secured profile."""
        for reply in self.session.get(wire.key(self.run, "status"), timeout=LEARNER_ANSWER_S):
            if reply.ok is not None and self._rejects.decode(reply.ok.payload.to_bytes(), "learner_status",
                                                             "learner", run=self.run) is not None:
                return True
        return False

    def _watch_learner(self) -> None:
        while not self.stopped.wait(LEARNER_POLL_S):
            try:
                answers = self.learner_answers()
            except Exception:  # noqa: BLE001 - a closing session ends the watch
                return
            with self._lock:
                if not answers:
                    self._learner_since = None
                elif self._learner_since is None:
                    self._learner_since = time.monotonic()

    def judges_tokens(self) -> bool:
        """Whether a missing actor token means a hung actor: only while the learner has
        answered this supervisor for `link_grace` s. Without it the link (or the learner) is
        down, every token goes at once, and the actors, acting into their spools, must be
        left alone."""
        with self._lock:
            return self._learner_since is not None and time.monotonic() - self._learner_since >= self.link_grace

    def _on_control(self, sample):
        m = self._rejects.decode(sample.payload.to_bytes(), "control", "learner")
        if m is not None and m["run"] == self.run and m["command"] == "stop":
            self.stopped.set()

    def _start(self, slot: int, generation: int, failures: int = 0):
        base_id, zenoh_args = self.slots[slot]
        aid = base_id + (f"r{generation}" if generation else "")
        with self._lock:
            self._lost.discard(aid)
        record = None if self.run_dir is None else str(self.run_dir / "deliveries" / f"{aid}.json")
        if record is not None:
            Path(record).parent.mkdir(parents=True, exist_ok=True)
        p = self._ctx.Process(target=actor_main, daemon=True, name=aid, args=(
            self.run, aid, zenoh_args, self.base_seed * 1000 + slot * 100 + generation, self.run_config,
            slot == 0), kwargs={"delivery_file": record, **self.bounds})
        p.start()
        return {"proc": p, "id": aid, "started": time.monotonic(), "generation": generation, "restart_at": None,
                "failures": failures}

    def _write_pids(self, slots: dict) -> None:
        if self.run_dir is not None:  # which process is which actor, for operators (and tests)
            atomic_write_text(self.run_dir / "actors.json",
                              json.dumps({s["id"]: s["proc"].pid for s in slots.values()}))

    def _unhealthy(self, s: dict) -> str | None:
        aid, p = s["id"], s["proc"]
        if not p.is_alive():
            return "exited"
        with self._lock:
            lost, alive = aid in self._lost, aid in self._alive
        if lost and self.judges_tokens():
            return "lost its liveliness token"
        if not alive and time.monotonic() - s["started"] > self.startup_timeout:
            return f"no liveliness token after {self.startup_timeout:.0f} s"
        return None

    def run_until_stopped(self, should_stop=lambda: False, log=print) -> int:
        """Supervise until stopped; returns the number of restarts."""
        slots = {i: self._start(i, 0) for i in range(self.num)}
        self._write_pids(slots)
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        last_stats = 0.0
        try:
            while not self.stopped.is_set() and not should_stop():
                now = time.monotonic()
                for i, s in slots.items():
                    if s["restart_at"] is None:
                        why = self._unhealthy(s)
                        if why is not None:
                            if s["proc"].is_alive():  # SIGKILL: a stopped process ignores SIGTERM
                                s["proc"].kill()
                                s["proc"].join(timeout=5)
                            # Backoff doubles with failures in a row; a run of a minute resets it.
                            s["failures"] = s["failures"] + 1 if now - s["started"] < STABLE_AFTER else 1
                            s["restart_at"] = now + backoff_s(s["failures"])
                            log(f"actor {s['id']} {why}; restarting in {s['restart_at'] - now:.0f} s")
                    elif now >= s["restart_at"]:
                        self.restarts += 1
                        slots[i] = self._start(i, s["generation"] + 1, s["failures"])
                        self._write_pids(slots)
                if now - last_stats >= 1.0:
                    last_stats = now
                    self._publish_stats()
                time.sleep(0.1)
        finally:
            self._publish_stats()
            for s in slots.values():
                s["proc"].join(timeout=STOP_GRACE_S)
                _kill(s["proc"])
        return self.restarts

    def _publish_stats(self) -> None:
        self._stats_pub.put(wire.encode("supervisor_stats", self.supervisor_id, run=self.run,
                                        supervisor_id=self.supervisor_id, actors=self.num,
                                        restarts=self.restarts))

    def close(self) -> None:
        self.stopped.set()
        self._watcher.join(timeout=LEARNER_ANSWER_S + 1)
        for s in self._subs:
            s.undeclare()
        self.session.close()


def _kill(p) -> None:
    if p.is_alive():
        p.terminate()
        p.join(timeout=5)
    if p.is_alive():
        p.kill()
        p.join(timeout=5)
