"""Robot backends for the hardware bridge: the small interface the safety monitor drives
(`RobotBackend`) and the real UR5 over ur-rtde (`RTDEBackend`).

`RTDEBackend` runs its own servo loop in a thread, as diffusion_policy's RTDE controller
does: every period it steps the commanded pose from the last one toward the latest target
under a linear and a rotational speed limit and sends it with `servoL`, paced by the
control interface's `initPeriod`/`waitPeriod`. It reads the protective and emergency stops
every cycle (as SenseAct reads the safety mode), counts missed deadlines, and every way
out (close, an exception in the loop, the end of the program) ends with `servoStop` and
then `stopScript`. Nobody but the loop and `stop` sends motion, and all control calls are
serialised by one lock, so `stop` from another thread can never be overtaken by a servoL.

Poses are tool0 [x, y, z, rx, ry, rz] in the base frame (metres, axis-angle): what
`getActualTCPPose` reports when the pendant's TCP offset is zero, as the bridge requires.
"""
from __future__ import annotations

import abc
import atexit
import functools
import math
import threading
import time
import weakref

import cv2
import numpy as np

from cbl_core.errors import CBLError

from .aruco import pose_matrix, pose_vector

NOT_INSTALLED = "ur-rtde is not installed: pip install 'cbl[robot]' (ur-rtde)"
# ur-rtde's own range checks (rtde_control_interface.h): servoL verifies lookahead
# in [0.03, 0.2] s and gain in [100, 2000], and checks speed and acceleration against
# UR_JOINT_VELOCITY_MAX 3.14 and UR_JOINT_ACCELERATION_MAX 40. Our speed is also a tool
# speed, so it keeps under the tighter UR_TOOL_VELOCITY_MAX 3.0 m/s.
FREQUENCY_MAX = 1000.0           # Hz; the controllers servo at 125 (CB-series) or 500 (e-Series)
SPEED_MAX = 3.0                  # m/s
ACCELERATION_MAX = 40.0          # m/s^2 (URScript's servol ignores it; ur-rtde validates it)
LOOKAHEAD_RANGE = (0.03, 0.2)    # s
GAIN_RANGE = (100.0, 2000.0)
ANGULAR_SPEED_MAX = 3.14         # rad/s, the joints' own limit
# The rotational limit: diffusion_policy's RealEnv pairs 0.25 m/s with max_rot_speed 0.6
# rad/s. Linear and rotational steps share one fraction of the remaining motion, so the
# tool moves on the straight SE(3) path and both parts arrive together.
ANGULAR_SPEED = 0.6              # rad/s
# servoStop's deceleration: ur-rtde's default (servoStop(a=10.0)).
SERVO_STOP_DECELERATION = 10.0
# A servoL target lasts one period (`time` = 1/frequency). When the next one goes out more
# than a whole period late, the controller has been left without a target: that cycle
# missed its deadline. Only counted while servoing; an idle loop has no deadline.
MISSED_DEADLINE_PERIODS = 2.0


def _as_pose(pose) -> np.ndarray:
    p = np.asarray(pose, dtype=float).reshape(-1)
    if p.shape != (6,) or not np.all(np.isfinite(p)):
        raise CBLError(f"a pose is 6 finite numbers [x, y, z, rx, ry, rz], got {np.asarray(pose).tolist()}")
    return p


def _one_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0] if text else ''}".rstrip(": ")


def _in_range(name: str, value, lo: float, hi: float, unit: str, lo_open: bool = False) -> float:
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


class RobotBackend(abc.ABC):
    """What the bridge needs of a robot. `servo_to` sets the servo loop's next target;
    `stop` holds the robot now and targets are ignored until `resume`; `close` ends for
    good and is idempotent. The context manager connects and closes on every way out,
    exceptions and KeyboardInterrupt included.

    `on_event(kind, detail)`, when set, hears "missed_deadline", "protective_stop",
    "emergency_stop" and "fault" from the backend's own thread."""

    period: float = 0.008            # s, one servo cycle
    on_event = None
    missed_deadlines = 0
    protective_stops = 0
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


def _close_at_exit(ref) -> None:
    backend = ref()
    if backend is not None:
        backend.close()


class RTDEBackend(RobotBackend):
    """The UR5 over ur-rtde. `control_factory(host, frequency)` and
    `receive_factory(host, frequency)` stand for `rtde_control.RTDEControlInterface` and
    `rtde_receive.RTDEReceiveInterface` (the frequency also paces `waitPeriod`)."""

    def __init__(self, host, frequency=125.0, speed=0.25, acceleration=0.5, lookahead=0.1, gain=300,
                 control_factory=None, receive_factory=None, angular_speed=ANGULAR_SPEED):
        if not isinstance(host, str) or not host.strip():
            raise CBLError(f"RTDE host must be a robot's address, got {host!r}")
        self.host = host.strip()
        self.frequency = _in_range("frequency", frequency, 0.0, FREQUENCY_MAX, "Hz", lo_open=True)
        self.speed = _in_range("speed", speed, 0.0, SPEED_MAX, "m/s", lo_open=True)
        self.acceleration = _in_range("acceleration", acceleration, 0.0, ACCELERATION_MAX, "m/s^2",
                                      lo_open=True)
        self.lookahead = _in_range("lookahead", lookahead, *LOOKAHEAD_RANGE, "s")
        self.gain = _in_range("gain", gain, *GAIN_RANGE, "")
        self.angular_speed = _in_range("angular_speed", angular_speed, 0.0, ANGULAR_SPEED_MAX, "rad/s",
                                       lo_open=True)
        self.period = 1.0 / self.frequency
        self._factories = (control_factory, receive_factory)
        self._lock = threading.RLock()       # every control call and the loop's state
        self._control = self._receive = None
        self._thread = None
        self._closing = threading.Event()
        self._shut = False
        self._held = False
        self._target = None                  # latest target; None: nothing to servo
        self._commanded = None               # the pose of the last servoL (or the start)
        self._pstop = self._estop = False
        self._reupload = False               # a protective stop ended the control script
        self._atexit = None
        self.missed_deadlines = 0
        self.protective_stops = 0
        self.error = None

    # ------------------------------------------------------------------ connection
    def connect(self) -> None:
        with self._lock:
            if self._shut or self._closing.is_set():
                raise CBLError("this RTDE backend is closed; make a new one to reconnect")
            if self._control is not None:
                return
        control_factory, receive_factory = self._factories
        if control_factory is None or receive_factory is None:
            try:
                import rtde_control
                import rtde_receive
            except ImportError:
                raise CBLError(NOT_INSTALLED) from None
            control_factory = control_factory or rtde_control.RTDEControlInterface
            receive_factory = receive_factory or rtde_receive.RTDEReceiveInterface
        try:
            # Receive first: the control interface uploads and starts the control script.
            receive = receive_factory(self.host, self.frequency)
            self._receive = receive
            self._control = control_factory(self.host, self.frequency)
            self._commanded = _as_pose(receive.getActualTCPPose())
        except CBLError:
            self._shutdown()
            raise
        except Exception as e:
            self._shutdown()
            raise CBLError(f"cannot connect to the UR5 at {self.host}: {_one_line(e)}") from None
        self._atexit = functools.partial(_close_at_exit, weakref.ref(self))
        atexit.register(self._atexit)  # a forgotten close still stops the robot at exit
        self._thread = threading.Thread(target=self._run, name=f"rtde-servo-{self.host}", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._closing.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout=max(1.0, 10 * self.period))
        self._shutdown()
        if self._atexit is not None:
            atexit.unregister(self._atexit)
            self._atexit = None

    def _shutdown(self) -> None:
        """servoStop then stopScript, once, whoever gets here first; then disconnect."""
        with self._lock:
            if self._shut:
                return
            self._shut, self._held, self._target = True, True, None
            control, receive = self._control, self._receive
            if control is not None:
                for name, args in (("servoStop", (SERVO_STOP_DECELERATION,)), ("stopScript", ())):
                    try:
                        getattr(control, name)(*args)
                    except Exception:  # a dead connection: the next call must still be tried
                        pass
            for iface in (control, receive):
                try:
                    if iface is not None and hasattr(iface, "disconnect"):
                        iface.disconnect()
                except Exception:
                    pass

    def _check_open(self) -> None:
        if self.error is not None:
            raise CBLError(f"the RTDE servo loop stopped: {_one_line(self.error)}")
        if self._shut or self._control is None:
            raise CBLError("the RTDE backend is not connected" if not self._shut else
                           "the RTDE backend is closed")

    # ------------------------------------------------------------------ state
    def tcp_pose(self) -> np.ndarray:
        self._check_open()
        return np.asarray(self._receive.getActualTCPPose(), dtype=float)

    def joint_positions(self) -> np.ndarray:
        self._check_open()
        return np.asarray(self._receive.getActualQ(), dtype=float)

    def protective_stopped(self) -> bool:
        return self._pstop

    def emergency_stopped(self) -> bool:
        return self._estop

    @property
    def held(self) -> bool:
        return self._held

    # ------------------------------------------------------------------ commands
    def servo_to(self, pose) -> bool:
        """Set the next target; False (and no motion) while held by `stop` or a stop."""
        pose = _as_pose(pose)
        with self._lock:
            self._check_open()
            if self._held:
                return False
            self._target = pose
            return True

    def stop(self) -> None:
        """servoStop now, in the caller's thread; hold until `resume`."""
        with self._lock:
            self._held, self._target = True, None
            if self._control is not None and not self._shut:
                self._control.servoStop(SERVO_STOP_DECELERATION)

    def resume(self) -> bool:
        """Accept targets again, starting from where the robot is (it decelerated past the
        last commanded pose). False while a protective or emergency stop lasts."""
        with self._lock:
            self._check_open()
            if self._pstop or self._estop:
                return False
            if self._reupload:
                # A protective stop ends ur-rtde's control script; it must be sent again.
                self._control.reuploadScript()
                self._reupload = False
            self._commanded = _as_pose(self._receive.getActualTCPPose())
            self._held, self._target = False, None
            return True

    # ------------------------------------------------------------------ the servo loop
    def _step(self, current: np.ndarray, target: np.ndarray) -> np.ndarray:
        """The next commanded pose: at most speed*period and angular_speed*period along the
        straight SE(3) path from `current` to `target`."""
        dp = target[:3] - current[:3]
        dist = float(np.linalg.norm(dp))
        R0, R1 = pose_matrix(current[3:], current[:3])[:3, :3], pose_matrix(target[3:], target[:3])[:3, :3]
        rel = cv2.Rodrigues(R0.T @ R1)[0].ravel()
        angle = float(np.linalg.norm(rel))
        alpha = 1.0
        if dist > 0.0:
            alpha = min(alpha, self.speed * self.period / dist)
        if angle > 0.0:
            alpha = min(alpha, self.angular_speed * self.period / angle)
        if alpha >= 1.0:
            return target.copy()
        T = np.eye(4)
        T[:3, :3] = R0 @ cv2.Rodrigues(rel * alpha)[0]
        T[:3, 3] = current[:3] + alpha * dp
        return pose_vector(T)

    def _emit(self, kind: str, detail) -> None:
        listener = self.on_event
        if listener is not None:
            listener(kind, detail)

    def _watch_stops(self) -> list:
        p = bool(self._receive.isProtectiveStopped())
        e = bool(self._receive.isEmergencyStopped())
        events = []
        with self._lock:
            if not self._shut and ((p and not self._pstop) or (e and not self._estop)):
                self._held, self._target = True, None
                self._control.servoStop(SERVO_STOP_DECELERATION)
                detail = {"safety_mode": int(self._receive.getSafetyMode())}
                if p and not self._pstop:
                    self.protective_stops += 1
                    self._reupload = True
                    events.append(("protective_stop", detail))
                if e and not self._estop:
                    events.append(("emergency_stop", detail))
            self._pstop, self._estop = p, e
        return events

    def _run(self) -> None:
        control = self._control
        last_servo = None
        try:
            while not self._closing.is_set():
                t_start = control.initPeriod()
                now = time.monotonic()
                events = self._watch_stops()
                if last_servo is not None and now - last_servo > MISSED_DEADLINE_PERIODS * self.period:
                    self.missed_deadlines += 1
                    events.append(("missed_deadline", {"late_s": now - last_servo - self.period,
                                                       "count": self.missed_deadlines}))
                sent = False
                with self._lock:
                    if not (self._held or self._shut or self._closing.is_set()) and self._target is not None:
                        pose = self._step(self._commanded, self._target)
                        control.servoL(pose.tolist(), self.speed, self.acceleration, self.period,
                                       self.lookahead, self.gain)
                        self._commanded, sent = pose, True
                last_servo = now if sent else None
                for kind, detail in events:  # outside the lock: listeners may call stop()
                    self._emit(kind, detail)
                control.waitPeriod(t_start)
        except BaseException as e:  # anything, even from a listener: the loop must not die quietly
            self.error = e
        finally:
            self._shutdown()
        if self.error is not None:
            self._emit("fault", _one_line(self.error))
