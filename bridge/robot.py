"""The robot interface of the bridge (`RobotBackend`): what the safety monitor and the
bridge's episodes drive, whether the robot is the twin (bridge.twin.TwinRobot) or a UR5
through ur-rtde (bridge.rtde_backend.RTDEBackend).

Poses are tool0 [x, y, z, rx, ry, rz] in the base frame (metres, axis-angle): what
`getActualTCPPose` reports when the pendant's TCP offset is zero, as the bridge requires.
"""
from __future__ import annotations

import abc
import math
import threading

import numpy as np

from cbl_core.errors import CBLError


def as_pose(pose) -> np.ndarray:
    p = np.asarray(pose, dtype=float).reshape(-1)
    if p.shape != (6,) or not np.all(np.isfinite(p)):
        raise CBLError(f"a pose is 6 finite numbers [x, y, z, rx, ry, rz], got {np.asarray(pose).tolist()}")
    return p


def one_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0] if text else ''}".rstrip(": ")


def in_range(name: str, value, lo: float, hi: float, unit: str, lo_open: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = math.nan
    ok = math.isfinite(v) and (v > lo if lo_open else v >= lo) and v <= hi
    if not ok:
        bracket = "(" if lo_open else "["
        unit = f" {unit}" if unit else ""
        raise CBLError(f"RTDE {name} must be in {bracket}{lo:g}, {hi:g}]{unit}, got {value!r}")
    return v


# s: a blocking robot call (servoStop waits for the script's answer) that takes longer than
# this has lost the controller; whoever called it goes on without it.
BLOCKING_CALL_TIMEOUT = 2.0


def bounded_call(call, *args):
    """`call(*args)` in a helper thread, given BLOCKING_CALL_TIMEOUT: a frozen controller must
    not freeze the caller (the bridge's last servoStop on the way out) with it. Its value,
    or None when it raised or did not return."""
    out = {}

    def run():
        try:
            out["value"] = call(*args)
        except Exception as e:  # noqa: BLE001 (a dead connection: the caller goes on)
            out["error"] = e
    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(BLOCKING_CALL_TIMEOUT)
    return out.get("value")


class RobotBackend(abc.ABC):
    """What the bridge needs of a robot. `servo_to` gives the next waypoint, one skill
    period ahead; `stop` holds the robot now and waypoints are ignored until `resume`,
    which restarts from the robot's actual pose; `close` ends for good and is idempotent.
    The context manager connects and closes on every way out, exceptions and
    KeyboardInterrupt included.

    `on_event(kind, detail)`, when set, hears "missed_deadline", "protective_stop",
    "emergency_stop", "hold", "servo_refused" and "fault" from the backend's own thread.
    `lock_step`: every `servo_to` is itself one skill period of the robot's time (the
    twin); otherwise the robot runs in wall-clock time and the caller paces."""

    period: float = 0.008            # s, one servo cycle
    lock_step = False
    on_event = None
    missed_deadlines = 0             # servo cycles that went out over a period late
    stalls = 0                       # of them, gaps longer than the controller's lookahead
    protective_stops = 0
    servo_false = 0                  # waypoints the controller refused (servoL returned False)
    max_step_mm = 0.0                # the largest commanded step of one servo period
    controller = None                # {"model", "version", "frequency"} once connected
    error = None                     # the exception that ended the servo loop, if one did

    @abc.abstractmethod
    def connect(self) -> None: ...

    @abc.abstractmethod
    def tcp_pose(self) -> np.ndarray: ...

    @abc.abstractmethod
    def joint_positions(self) -> np.ndarray: ...

    @abc.abstractmethod
    def servo_to(self, pose) -> bool: ...

    @abc.abstractmethod
    def stop(self) -> None: ...

    @abc.abstractmethod
    def resume(self) -> bool: ...

    @abc.abstractmethod
    def close(self) -> None: ...

    @abc.abstractmethod
    def protective_stopped(self) -> bool: ...

    def emergency_stopped(self) -> bool:
        return False

    def hold_reason(self):
        """Why the robot itself says hold now (a stop, a paused program, a refusal), else None."""
        return "protective stop" if self.protective_stopped() else None

    def resumable(self) -> bool:
        """Whether `resume()` can clear the hold itself (e.g. by starting the robot's program again)."""
        return False

    def fatal_reason(self):
        """Why the robot can no longer be driven (an emergency stop, a fault), else None."""
        return "emergency stop" if self.emergency_stopped() else None

    def commanded_pose(self) -> np.ndarray:
        """The pose the robot is commanded to: the reference of the next step's speed, never
        the actual pose, which lags the command while moving."""
        return self.tcp_pose()

    def sync(self) -> None:
        """Forget waypoints in flight: the robot holds where it is (a new episode)."""

    def stats(self) -> dict:
        return {"max_step_mm": round(float(self.max_step_mm), 3), "servo_false": int(self.servo_false),
                "missed_deadlines": int(self.missed_deadlines), "stalls": int(self.stalls),
                "protective_stops": int(self.protective_stops)}

    def __enter__(self):
        try:
            self.connect()
        except BaseException:
            self.close()  # a half-made connection must still end with servoStop/stopScript
            raise
        return self

    def __exit__(self, *exc) -> bool:
        self.close()
        return False
