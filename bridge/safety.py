"""Safety enforced in the bridge, whatever the policy or the network says.

`SafetyMonitor`: the only path to `backend.servo_to`. It refuses the first pose of a batch
that is outside the box, too fast, without an IK solution within the joint limits, or
outside the HAP envelope; its watchdog stops the robot when the markers go stale or the
servo loop stalls past the controller's lookahead; a protective stop pauses it, too many
abort (`BridgeAbort`).
The limits and the run log are in `bridge.safety_limits`, the operator's abort key in
`bridge.operator_key`. Times passed in (`now`) are seconds of the monitor's clock:
time.monotonic() on hardware, the twin's simulated time on the twin (`clock`).
"""
from __future__ import annotations

import collections
import contextlib
import functools
import logging
import math
import threading
import time
from collections.abc import Mapping

import numpy as np

from cbl_core import ur5_kinematics as kin
from cbl_core.errors import CBLError

from .run_log import RunLog
from .safety_limits import REL_SLACK, SafetyLimits

__all__ = ["BridgeAbort", "RunLog", "SafetyLimits", "SafetyMonitor"]


class BridgeAbort(CBLError):
    """The bridge must end: too many protective stops, an emergency stop or a dead servo loop."""

log = logging.getLogger(__name__)

# m/s: a step slower than this has not set the tool moving; a robot settling on its last
# target still creeps (the twin: 0.013 m/s three periods after its last command).
REST_SPEED = 0.025


class SafetyMonitor:
    """See the module docstring. `envelope` is the HAP constraint (its `passes`) or any
    callable poses (N, 6) -> (N,) bool; `ik(poses, q_ref)` returns (q (N, K, 6), valid
    (N, K)) like `ik_within_limits`, the default (with these limits' joint limits).

    Lock order is always monitor, then backend; the backend calls back (`on_event`) from
    its servo thread holding no lock, so a stop from there is immediate."""

    def __init__(self, limits: SafetyLimits, backend, log_path, envelope=None, ik=None, clock=time.monotonic):
        self.limits, self.backend, self.envelope, self.clock = limits, backend, envelope, clock
        self._ik = ik or functools.partial(kin.ik_within_limits, lower=np.array(limits.joint_lower),
                                           upper=np.array(limits.joint_upper))
        self.log = RunLog(log_path)
        self._lock = threading.RLock()
        self.aborted = None                 # the reason, once aborted: everything is refused
        self.resumes = 0                    # holds ended: each restarts the robot from where it stands
        self._fatal = False                 # aborted by the safety system: BridgeAbort is raised
        self._hold = "waiting for fresh markers"  # refused until fresh markers (stale, deadline)
        self._paused = None                 # a protective stop: refused until it clears
        self._marker_time = None            # capture time of the oldest marker of the last fresh feed
        self._oldest_marker = None          # and which marker that was
        self._last = None                   # (pose, velocity, q, time) of the last command
        self._dt = None
        self._pstop_times = collections.deque()
        self._seen_pstops = int(getattr(backend, "protective_stops", 0))
        self._seen_stalls = int(getattr(backend, "stalls", 0))
        self._watchdog, self._watchdog_stop = None, threading.Event()
        self.log.write("limits", limits=limits.to_dict())
        for text in limits.loosened:
            log.warning("safety override: %s", text)
            self.log.write("override", reason=text)
        if hasattr(backend, "on_event"):
            backend.on_event = lambda kind, detail: self._sync_backend()

    # ------------------------------------------------------------------ stops and aborts
    def _refusal(self):
        return (f"aborted: {self.aborted}" if self.aborted else
                f"paused: {self._paused}" if self._paused else self._hold)

    @property
    def holding(self):
        """Why commands are refused before any check (an abort, a pause, a hold), else None."""
        with self._lock:
            return self._refusal()

    def raise_if_aborted(self) -> None:
        """BridgeAbort once the safety system has aborted (from any thread)."""
        if self._fatal:
            # The abort may have come from the servo thread, still stopping the robot: close
            # is idempotent and returns once servoStop and stopScript have gone out.
            self.backend.close()
            raise BridgeAbort(f"bridge aborted: {self.aborted}")

    def _stop(self, kind: str, reason: str) -> None:
        """Hold the robot; called with the lock held, so no resume can slip in between. A
        stop that raises has lost the robot: the error ends the caller (the servo loop's
        own shutdown, the watchdog's abort, or the bridge)."""
        self._last = None
        self.backend.stop()
        self.log.write(kind, reason=reason)

    def _abort(self, reason: str, fatal: bool) -> None:
        with self._lock:
            if self.aborted:
                return
            self.aborted, self._fatal, self._last = reason, fatal, None
            with contextlib.suppress(Exception):  # close() below still sends servoStop and stopScript
                self.backend.stop()
            self.log.write("abort", reason=reason)
        self.backend.close()  # outside the lock: close joins the servo thread, which may be calling us

    def abort(self, reason: str = "operator") -> None:
        """The operator key: stop at once, end the robot program, refuse everything after."""
        self._abort(reason, fatal=False)

    def _sync_backend(self) -> None:
        """Act on what the backend reported: protective stops, missed deadlines, faults."""
        b, fatal = self.backend, None
        with self._lock:
            if self.aborted:
                return
            now, window = self.clock(), self.limits.protective_stop_window
            most = self.limits.max_protective_stops
            count = int(getattr(b, "protective_stops", 0))
            new, self._seen_pstops = count - self._seen_pstops, count
            self._pstop_times.extend([now] * max(new, 0))
            while self._pstop_times and now - self._pstop_times[0] > window:
                self._pstop_times.popleft()
            n = len(self._pstop_times)
            if new > 0 and n > most:
                fatal = f"{n} protective stops within {window:g} s (at most {most})"
            elif new > 0:
                self._paused = f"protective stop ({n} within {window:g} s)"
                self._stop("protective_stop", self._paused)
            # A short miss the controller's lookahead smooths (bridge.rtde_backend); a stall
            # left the robot standing off the path.
            stalls = int(getattr(b, "stalls", 0))
            if stalls > self._seen_stalls:
                self._seen_stalls = stalls
                if self._hold is None and self._paused is None:
                    self._hold = (f"servo stall: a gap over the lookahead ({stalls} so far, "
                                  f"{int(getattr(b, 'missed_deadlines', 0))} missed deadlines)")
                    self._stop("stop", self._hold)
            held = b.hold_reason()
            if held is not None and self._paused is None and fatal is None:
                # The robot says hold (a paused program, a safeguard stop, stale output, a
                # refused servoL): refuse everything until it clears and the markers are fresh.
                self._paused = f"robot: {held}"
                self._stop("robot_hold", self._paused)
            fatal = b.fatal_reason() or fatal
            if getattr(b, "error", None) is not None:
                fatal = f"servo loop failed: {b.error}"
        if fatal:
            self._abort(fatal, fatal=True)

    # ------------------------------------------------------------------ the watchdog
    def feed_markers(self, now: float, ages) -> None:
        """The ages (s) of the markers the bridge needs, by id or in order; None, NaN or inf
        for one not seen. One missing or too old stops the robot at once; all fresh end a
        hold (and a pause whose protective stop has cleared) and resume the robot."""
        items = list(ages.items()) if isinstance(ages, Mapping) else list(enumerate(ages))
        bad = None if items else "no markers"
        for key, age in items:
            a = math.inf if age is None else float(age)
            if not (math.isfinite(a) and a <= self.limits.marker_max_age):
                bad = (f"marker {key} missing" if not math.isfinite(a) else
                       f"marker {key} is {a:.3f} s old (> {self.limits.marker_max_age:g} s)")
                break
        with self._lock:
            if self.aborted:
                return
            if bad:
                self._marker_time = None
                if self._hold is None:
                    self._hold = bad
                    self._stop("stop", bad)
            else:
                self._oldest_marker, oldest = max(items, key=lambda kv: float(kv[1]))
                self._marker_time = now - float(oldest)
                cleared = False
                if self._paused and (self.backend.hold_reason() is None or self.backend.resumable()):
                    self._paused, cleared = None, True
                if self._hold and not self._paused:
                    self._hold, cleared = None, True
                if cleared and not self._paused:
                    self._last = None
                    if self.backend.resume():
                        self.resumes += 1
                        self.log.write("resume", reason="fresh markers")
                    else:
                        self._paused = f"robot: {self.backend.hold_reason() or 'cannot resume'}"

    def tick(self, now: float) -> None:
        """The watchdog's check, every control period: markers older than the limit stop the
        robot. Raises BridgeAbort once the safety system has aborted."""
        self._sync_backend()
        with self._lock:
            if not self.aborted and self._hold is None:
                age = math.inf if self._marker_time is None else now - self._marker_time
                if age > self.limits.marker_max_age:
                    self._hold = (f"markers stale: marker {self._oldest_marker} is {age:.3f} s old "
                                  f"(> {self.limits.marker_max_age:g} s)")
                    self._stop("stop", self._hold)
        self.raise_if_aborted()

    def start_watchdog(self) -> None:
        """Tick from a thread every backend period, on the monotonic clock."""
        if self._watchdog is None:
            self._watchdog = threading.Thread(target=self._watch, name="safety-watchdog", daemon=True)
            self._watchdog.start()

    def _watch(self) -> None:
        period = self.backend.period
        next_tick = time.monotonic() + period
        while not self._watchdog_stop.wait(max(0.0, next_tick - time.monotonic())):
            # After a stall, look at once (and then every period again), never in a burst.
            next_tick = max(next_tick + period, time.monotonic())
            try:
                self.tick(time.monotonic())
            except BridgeAbort:
                return
            except Exception as e:  # a watchdog that cannot watch must not let the robot move
                self._abort(f"watchdog failed: {type(e).__name__}: {e}", fatal=True)
                return

    def close(self) -> None:
        """End the watchdog and the log (the backend is its owner's to close)."""
        self._watchdog_stop.set()
        if self._watchdog is not None and self._watchdog is not threading.current_thread():
            self._watchdog.join(timeout=1.0)
        self.log.close()

    # ------------------------------------------------------------------ the checks
    def _violation(self, P: np.ndarray, dt: float):
        """(allowed, reason, velocities, IK solutions) of poses P (N, 6) from here on: the
        last command while in flight (under two steps old) or else the robot's commanded
        pose and its joints, at rest. The servo loop and the controller's lookahead lag
        behind the commands, so the actual TCP is never the reference: measured from it,
        the lag would read as a jump."""
        L, last = self.limits, self._last
        if last is not None and self.clock() - last[3] <= 2 * dt:
            ref, ref_v, q_ref = last[:3]
        else:
            # At rest: from where the robot is commanded to be, which the actual pose trails.
            ref, ref_v, q_ref = self.backend.commanded_pose(), None, self.backend.joint_positions()
        if ref_v is not None and float(np.linalg.norm(ref_v)) <= REST_SPEED:
            ref_v = None  # commanded to creep: still at rest, as check_batch saw it
        with np.errstate(all="ignore"):
            seq = np.vstack([np.asarray(ref, float)[None], P])
            dpos, drot = kin.pose_distance(seq[:-1], seq[1:])
            V = np.diff(seq[:, :3], axis=0) / dt
            V_before = np.vstack([np.zeros(3) if ref_v is None else ref_v, V[:-1]])
            acc = np.linalg.norm(V - V_before, axis=1) / dt
            if ref_v is None:
                # From rest only the speed binds, as in diffusion_policy's servo loop, up to
                # the first step that moves: a batch may begin where the tool already stands.
                moving = np.flatnonzero(dpos / dt > REST_SPEED)
                acc[:(int(moving[0]) if moving.size else len(acc) - 1) + 1] = 0.0
            lo, hi, pos = np.array(L.workspace_min), np.array(L.workspace_max), P[:, :3]

            def box(i):
                ax = int(np.argmax(~((pos[i] >= lo) & (pos[i] <= hi))))
                side = f"< {lo[ax]:g}" if not pos[i, ax] >= lo[ax] else f"> {hi[ax]:g}"
                return f"outside the workspace box: {'xyz'[ax]} {pos[i, ax]:.3f} {side}"

            checks = [(np.isfinite(P).all(1), lambda i: "not a finite pose"),
                      (np.all((pos >= lo) & (pos <= hi), 1), box),
                      (dpos / dt <= L.max_speed * (1 + REL_SLACK),
                       lambda i: f"speed {dpos[i] / dt:.3f} m/s > {L.max_speed:g} m/s"),
                      (drot / dt <= L.max_angular_speed * (1 + REL_SLACK),
                       lambda i: f"angular speed {drot[i] / dt:.3f} rad/s > {L.max_angular_speed:g} rad/s"),
                      (acc <= L.max_acceleration * (1 + REL_SLACK),
                       lambda i: f"acceleration {acc[i]:.3f} m/s^2 > {L.max_acceleration:g} m/s^2")]
        k, reason = len(P), None
        for ok, why in checks:  # the first pose refused; at one pose, the first check
            bad = np.flatnonzero(~ok)
            if bad.size and bad[0] < k:
                k, reason = int(bad[0]), why(int(bad[0]))
        k_ik, why, qs = self._ik_chain(P[:k], dt, q_ref)
        k, reason = (k_ik, why) if k_ik < k else (k, reason)
        if self.envelope is not None and k > 0:
            try:
                ok = np.asarray(getattr(self.envelope, "passes", self.envelope)(P[:k]), bool)
                bad = np.flatnonzero(~np.broadcast_to(ok, (k,)) if ok.ndim == 0 else ~ok.reshape(k))
                k, reason = (int(bad[0]), "outside the HAP envelope") if bad.size else (k, reason)
            except Exception as e:  # a broken check refuses: it cannot vouch for any pose
                k, reason = 0, f"HAP envelope check failed: {type(e).__name__}: {e}"
        return k, reason, V, qs

    def _ik_chain(self, P: np.ndarray, dt: float, q_ref):
        """Follow the IK solution nearest to the last one, from q_ref: refuse the first pose
        with no solution within the joint limits, or whose nearest needs a joint faster
        than max_joint_speed over dt (a singularity or a branch change)."""
        qs, L = [], self.limits
        if len(P) == 0:
            return 0, None, qs
        q_all, valid = (np.asarray(a) for a in self._ik(P, np.asarray(q_ref, float)))
        q_prev = np.asarray(q_ref, float)
        for i in range(len(P)):
            step = kin.joint_delta(q_all[i][valid[i]], q_prev)
            step = step[kin.within_limits(q_prev + step, np.array(L.joint_lower), np.array(L.joint_upper))]
            if not len(step):
                return i, "no IK solution within the joint limits", qs
            step = step[int(np.argmin(np.max(np.abs(step), axis=1)))]
            speed = float(np.max(np.abs(step))) / dt
            if speed > L.max_joint_speed * (1 + REL_SLACK):
                return i, (f"joint speed {speed:.2f} rad/s > {L.max_joint_speed:.2f} rad/s "
                           "(a singularity or a branch change)"), qs
            q_prev = q_prev + step
            qs.append(q_prev)
        return len(P), None, qs

    def check_batch(self, poses, dt: float):
        """(allowed, reason): poses[:allowed] pass every check and poses[allowed] is refused
        (and logged) for `reason`; (len(poses), None) when all pass."""
        P = np.asarray(poses, dtype=float)
        P = P[None] if P.ndim == 1 else P
        if P.ndim != 2 or P.shape[1] != 6 or len(P) == 0:
            raise ValueError(f"check_batch takes poses (N, 6), got shape {np.shape(poses)}")
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt must be a positive time step, got {dt!r}")
        self._sync_backend()
        with self._lock:
            k, reason = 0, self._refusal()
            kind = "held" if reason is not None and not self.aborted else "refused"
            if reason is None:
                self._dt = float(dt)
                k, reason, _, _ = self._violation(P, float(dt))
            if reason is not None:
                self.log.write(kind, P[min(k, len(P) - 1)], reason, index=k)
        self.raise_if_aborted()
        return k, reason

    def command(self, pose, dt: float | None = None) -> bool:
        """Re-check one pose (its speed over dt, by default the last batch's) and, if it
        passes, hand it to the servo loop. False when refused (logged with the reason)."""
        pose = np.asarray(pose, dtype=float).reshape(-1)
        if pose.shape != (6,):
            raise ValueError(f"command takes one pose (6,), got shape {np.shape(pose)}")
        dt = self._dt if dt is None else float(dt)
        if dt is None or not dt > 0:
            raise ValueError("command() needs a dt > 0: pass it or call check_batch first")
        self._sync_backend()
        with self._lock:
            reason = self._refusal()
            # held: a pause or hold refused it before any check (nothing was wrong with the pose)
            kind = "held" if reason is not None and not self.aborted else "refused"
            if reason is None:
                _, reason, V, qs = self._violation(pose[None], dt)
            if reason is None:
                try:
                    if not self.backend.servo_to(pose):
                        reason, kind = "the robot is holding (stopped)", "held"
                except CBLError as e:
                    reason = f"the robot refused: {e}"
            if reason is None:
                self._last = (pose.copy(), V[0], qs[0], self.clock())
                self.log.write("command", pose)
            else:
                self.log.write(kind, pose, reason)
        self._sync_backend()
        self.raise_if_aborted()
        return reason is None
