"""The UR5 over ur-rtde: the bridge's robot backend on hardware (and on `cbl ursim`).

A servo loop in its own thread at the controller's rate (125 Hz on a CB-series, up to
500 Hz on an e-Series), as diffusion_policy's RTDE controller runs one, at real-time
priority where the OS allows (cbl_core.realtime). It sleeps to each period's deadline: ur-rtde's
`waitPeriod` spins through the end of every period, 20% of a core at 125 Hz measured here,
which on a small robot PC is taken from the perception and refinement. Every cycle it:
1. reads the controller's state (runtime state, safety status bits, robot status bits,
   the receive timestamp) and judges it (bridge.controller_state.assess): anything but
   "move" holds the robot, an emergency stop or a fault aborts;
2. kicks the controller's RTDE watchdog (`setWatchdog` at connect), unless the
   controller's output went stale: then the bridge cannot see the robot and lets the
   controller's dead-man stop it. A bridge that freezes or dies stops kicking too;
3. sends the next `servoL` pose: the skill's waypoints come one per skill period
   (`waypoint_period`, 50 ms at the tasks' 20 Hz) and the loop interpolates from the last
   commanded pose to the newest waypoint over that period, so the executed timing is the
   skill's; no period's step ever exceeds `speed` (and `angular_speed`) times the period.
   A servoL that returns False (the program paused, stopped, or a stop) holds the robot.

Motion resumes only through `resume()`, from the robot's actual pose: a pause never ends
in a jump. Every way out (close, an exception in the loop, the end of the program) ends
with `servoStop` and then `stopScript`. All control calls are serialised by one lock, so
`stop` from another thread can never be overtaken by a servoL.

Poses are tool0 [x, y, z, rx, ry, rz] in the base frame (metres, axis-angle): what
`getActualTCPPose` reports when the pendant's TCP offset is zero, which connect checks.
"""
from __future__ import annotations

import atexit
import functools
import threading
import time
import weakref

import numpy as np

from cbl_core import ur5_kinematics as kin
from cbl_core.errors import CBLError
from cbl_core.realtime import make_realtime

from . import connect_checks as checks
from .controller_state import RUNTIME_STOPPED, ControllerState, OutputAge, assess
from .robot import BLOCKING_CALL_TIMEOUT, RobotBackend, as_pose, in_range, one_line, bounded_call

NOT_INSTALLED = "ur-rtde is not installed: pip install 'cbl[robot]' (ur-rtde)"
# ur-rtde's own range checks (rtde_control_interface.h): servoL verifies lookahead in
# [0.03, 0.2] s and gain in [100, 2000]. Our speed is a tool speed: under UR_TOOL_VELOCITY_MAX.
FREQUENCY_MAX = checks.FREQUENCY_MAX_E  # Hz: RTDE's most (e-Series); connect checks the series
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
# missed its deadline (counted and reported). Only while servoing; an idle loop has none.
# A gap shorter than the lookahead is smoothed by the controller (the robot slows toward
# its last target) and the step clamp bounds the catch-up: no stop. A gap longer than it
# is a stall: the robot has stood at a point of the path the skill has left, and the
# safety monitor stops until fresh markers (a stop, a resume and an eased return).
MISSED_DEADLINE_PERIODS = 2.0
# The controller stops the program when no kick comes for 1/WATCHDOG_FREQUENCY s: 0.5 s.
# ur-rtde's servoStop blocks until the robot stands, with no kick going out (20 to 100 ms
# here, seconds on a starved host); at 10 Hz the watchdog ended the program in the middle
# of the bridge's own stops. A dead bridge's robot holds its last (checked) target until then.
WATCHDOG_FREQUENCY = 2.0         # Hz
# ur-rtde's own receive threads at this SCHED_FIFO priority (its rt_priority argument),
# above the servo loop's (cbl_core.realtime.PRIORITY): the state the loop reads each cycle
# must have arrived. Without the right to real-time scheduling ur-rtde carries on without it.
RTDE_THREAD_PRIORITY = 30


def _close_at_exit(ref) -> None:
    backend = ref()
    if backend is not None:
        backend.close()


class RTDEBackend(RobotBackend):
    """See the module docstring. `control_factory(host, frequency)`,
    `receive_factory(host, frequency)` and `dashboard_factory(host)` stand for
    `rtde_control.RTDEControlInterface`, `rtde_receive.RTDEReceiveInterface` and
    `dashboard_client.DashboardClient`. `clock` times the loop's bookkeeping."""

    def __init__(self, host, frequency=125.0, speed=0.25, acceleration=0.5, lookahead=0.1, gain=300,
                 waypoint_period=0.05, watchdog_frequency=None, control_factory=None,
                 receive_factory=None, dashboard_factory=None, angular_speed=ANGULAR_SPEED):
        if not isinstance(host, str) or not host.strip():
            raise CBLError(f"RTDE host must be a robot's address, got {host!r}")
        self.host = host.strip()
        self.frequency = in_range("frequency", frequency, 0.0, FREQUENCY_MAX, "Hz", lo_open=True)
        self.speed = in_range("speed", speed, 0.0, SPEED_MAX, "m/s", lo_open=True)
        self.acceleration = in_range("acceleration", acceleration, 0.0, ACCELERATION_MAX, "m/s^2",
                                      lo_open=True)
        self.lookahead = in_range("lookahead", lookahead, *LOOKAHEAD_RANGE, "s")
        self.gain = in_range("gain", gain, *GAIN_RANGE, "")
        self.angular_speed = in_range("angular_speed", angular_speed, 0.0, ANGULAR_SPEED_MAX, "rad/s",
                                       lo_open=True)
        self.period = 1.0 / self.frequency
        self.waypoint_period = in_range("waypoint_period", waypoint_period, 0.0, 1.0, "s", lo_open=True)
        # The loop kicks once a cycle: the watchdog must allow a few missed cycles.
        most = self.frequency / 4.0
        self.watchdog_frequency = in_range("watchdog_frequency", min(WATCHDOG_FREQUENCY, most) if watchdog_frequency
                                            is None else watchdog_frequency, 0.0, most, "Hz", lo_open=True)
        self._factories = (control_factory, receive_factory, dashboard_factory)
        self._lock = threading.RLock()       # every control call and the loop's state
        self._control = self._receive = None
        self._thread = None
        self._closing = threading.Event()
        self._shut = False
        self._shutdown_done = threading.Event()
        self._held = False                   # by stop(), or by the loop (a stop, a refusal)
        self._segment = None                 # (from pose, to pose, t from, t to): the waypoint in flight
        self._commanded = None               # the pose of the last servoL (or the actual, after a resync)
        self._hold_reason = None             # the controller's reason to hold, this cycle
        self._hold_code = None
        # The program stopped for a reason this backend saw (a protective stop, its own stall
        # or stale output, which the watchdog ends): resume() may upload it again. A stop it
        # cannot explain (the pendant's Stop) ends the run.
        self._expect_restart = False
        self._armed = False                  # the running program's watchdog is set
        self._last_kick = None               # when the watchdog was last kicked (monotonic)
        self._refused = None                 # servoL returned False: why, until resume()
        self._fatal_reason = None
        self._pstop = self._estop = False
        self._output_age = OutputAge()
        self._atexit = None
        self.controller = None
        self.missed_deadlines = self.stalls = self.protective_stops = self.servo_false = 0
        self.max_step_mm = 0.0
        self.stale_stops = 0
        self.realtime = None                 # whether the servo thread got SCHED_FIFO
        self.error = None

    # ------------------------------------------------------------------ connection
    def _imports(self):
        control_factory, receive_factory, dashboard_factory = self._factories
        if None in self._factories:
            try:
                import dashboard_client
                import rtde_control
                import rtde_receive
            except ImportError:
                raise CBLError(NOT_INSTALLED) from None
            control_factory = control_factory or rtde_control.RTDEControlInterface
            receive_factory = receive_factory or rtde_receive.RTDEReceiveInterface
            dashboard_factory = dashboard_factory or dashboard_client.DashboardClient
        return control_factory, receive_factory, dashboard_factory

    def connect(self) -> None:
        with self._lock:
            if self._shut or self._closing.is_set():
                raise CBLError("this RTDE backend is closed; make a new one to reconnect")
            if self._control is not None:
                return
        control_factory, receive_factory, dashboard_factory = self._imports()
        try:
            # Ask the dashboard what this controller is before RTDE runs at a rate it may not serve.
            dashboard = dashboard_factory(self.host)
            dashboard.connect()
            try:
                version = checks.parse_version(dashboard.polyscopeVersion())
            finally:
                dashboard.disconnect()
            checks.check_frequency(self.frequency, version)
            # Receive first: the control interface uploads and starts the control script.
            receive = receive_factory(self.host, self.frequency, rt_priority=RTDE_THREAD_PRIORITY)
            self._receive = receive
            checks.check_modes(receive.getRobotMode(), receive.getSafetyMode())
            self._control = control_factory(self.host, self.frequency, rt_priority=RTDE_THREAD_PRIORITY)
            checks.check_tcp_offset(self._control.getTCPOffset())
            checks.check_kinematics(receive.getActualQ(), receive.getActualTCPPose())
            if not self._control.setWatchdog(self.watchdog_frequency):
                raise CBLError("the controller refused setWatchdog")
            self._armed = True
            self._kick()  # armed now: the loop's first cycle may come later than the watchdog allows
            self._commanded = as_pose(receive.getActualTCPPose())
            self.controller = {"model": "UR5", "version": ".".join(map(str, version)),
                               "series": checks.controller_series(version), "frequency": self.frequency}
        except CBLError:
            self._shutdown()
            raise
        except Exception as e:
            self._shutdown()
            raise CBLError(f"cannot connect to the UR5 at {self.host}: {one_line(e)}") from None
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
        """servoStop then stopScript, once, whoever gets here first; then disconnect. Whoever
        comes second waits until that is done: the robot is stopped when close() returns."""
        with self._lock:
            second = self._shut
            self._shut = True
        if second:
            self._shutdown_done.wait(4 * BLOCKING_CALL_TIMEOUT)
            return
        try:
            self._stop_and_disconnect()
        finally:
            self._shutdown_done.set()

    def _stop_and_disconnect(self) -> None:
        with self._lock:
            self._held, self._segment = True, None
            control, receive = self._control, self._receive
            if control is not None:
                # One last kick: the stop below must be this program's servoStop and stopScript,
                # not the watchdog's (servoStop waits for the robot to stand).
                bounded_call(control.kickWatchdog)
                bounded_call(control.servoStop, SERVO_STOP_DECELERATION)
                try:
                    control.stopScript()
                except Exception:  # a dead connection: disconnecting must still be tried
                    pass
            for iface in (control, receive):
                try:
                    if iface is not None and hasattr(iface, "disconnect"):
                        iface.disconnect()
                except Exception:
                    pass
            # Let ur-rtde's objects go now: their destructors disconnect again, sleeping 0.5 s
            # each with the GIL held, which at a later garbage collection would stall every
            # other thread of the process (another backend's servo loop among them).
            self._control = self._receive = None

    def _check_open(self) -> None:
        if self.error is not None:
            raise CBLError(f"the RTDE servo loop stopped: {one_line(self.error)}")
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

    def commanded_pose(self) -> np.ndarray:
        with self._lock:
            self._check_open()
            return self._commanded.copy()

    def protective_stopped(self) -> bool:
        return self._pstop

    def emergency_stopped(self) -> bool:
        return self._estop

    def hold_reason(self):
        with self._lock:
            if self._refused is not None:
                return self._refused
            return self._hold_reason

    def fatal_reason(self):
        return self._fatal_reason

    def resumable(self) -> bool:
        """Held only by a program that stopped for a reason this backend saw: resume() uploads it again."""
        with self._lock:
            return self._refused is None and self._hold_code == "not_playing" and self._expect_restart

    @property
    def held(self) -> bool:
        return self._held

    def stats(self) -> dict:
        return {"max_step_mm": round(self.max_step_mm, 3), "servo_false": self.servo_false,
                "missed_deadlines": self.missed_deadlines, "stalls": self.stalls, "protective_stops": self.protective_stops,
                "stale_stops": self.stale_stops, "realtime": self.realtime}

    # ------------------------------------------------------------------ commands
    def servo_to(self, pose) -> bool:
        """The next waypoint, to be reached one waypoint period from now; False (and no
        motion) while held by `stop`, a stop or a refusal."""
        pose = as_pose(pose)
        with self._lock:
            self._check_open()
            if self._held:
                return False
            now = time.monotonic()
            self._segment = (self._commanded.copy(), pose, now, now + self.waypoint_period)
            return True

    def stop(self) -> None:
        """servoStop now, in the caller's thread; hold until `resume`."""
        with self._lock:
            self._held, self._segment = True, None
            if self._control is not None and not self._shut and self._hold_code != "stale":
                # servoStop waits for the script's answer (stale output never brings it), and
                # no kick goes out meanwhile: kick first, so the watchdog's whole period is left
                self._kick()
                self._control.servoStop(SERVO_STOP_DECELERATION)

    def sync(self) -> None:
        """Forget the waypoint in flight and take the actual pose as the commanded one (the
        arm may have been moved between episodes)."""
        with self._lock:
            self._check_open()
            self._segment = None
            self._commanded = as_pose(self._receive.getActualTCPPose())

    def resume(self) -> bool:
        """Accept waypoints again, starting from where the robot is. False while the
        controller still says hold; a program that stopped (a protective stop, the
        watchdog, the pendant) is uploaded again first."""
        with self._lock:
            self._check_open()
            state = self._read_state()
            verdict = assess(state, self.period)
            if verdict.code == "not_playing" and state.runtime_state == RUNTIME_STOPPED and self._expect_restart:
                # ur-rtde's control script ended (a protective stop, the watchdog, stopScript):
                # send it again, then judge the controller afresh. A paused program is the
                # operator's to play again: the bridge never presses play.
                try:
                    self._armed = False
                    if not self._control.reuploadScript():
                        return False
                except RuntimeError as e:
                    # ur-rtde's reuploadScript stops a program its cached state still shows as
                    # running through the dashboard, which throws when the program has just
                    # ended: the next resume, on fresher state, uploads it plainly.
                    self._emit("upload_failed", one_line(e))
                    return False
                verdict = assess(self._read_state(), self.period)
            if verdict.kind != "move":
                return False
            if not self._armed:  # a new program has no watchdog until it is set again
                if not self._control.setWatchdog(self.watchdog_frequency):
                    return False
                self._armed = True
                self._kick()
            self._commanded = as_pose(self._receive.getActualTCPPose())
            self._held, self._segment, self._refused, self._hold_reason = False, None, None, None
            self._hold_code, self._expect_restart = None, False
            return True

    # ------------------------------------------------------------------ the servo loop
    def _next_pose(self, now: float) -> np.ndarray | None:
        """This period's servoL pose: the waypoint segment at the end of this period, then at
        most speed and angular_speed times the period from the last commanded pose along the
        straight SE(3) path (position and rotation arrive together)."""
        if self._segment is None:
            return None
        start, end, t0, t1 = self._segment
        w = 1.0 if t1 <= t0 else min(1.0, max(0.0, (now + self.period - t0) / (t1 - t0)))
        goal = end if w >= 1.0 else kin.interpolate_poses(start, end, w)
        dist, angle = (float(x) for x in kin.pose_distance(self._commanded, goal))
        alpha = min(1.0, self.speed * self.period / dist if dist > 0 else 1.0,
                    self.angular_speed * self.period / angle if angle > 0 else 1.0)
        return np.array(goal, float) if alpha >= 1.0 else kin.interpolate_poses(self._commanded, goal, alpha)

    def _kick(self) -> None:
        self._control.kickWatchdog()
        self._last_kick = time.monotonic()

    def _read_state(self) -> ControllerState:
        r = self._receive
        ts = float(r.getTimestamp())
        # The age against the time of this read, not `now`: a `now` taken before a wait for
        # the lock would make the delivery look faster than it can be, and every later
        # package older than it is (OutputAge keeps the fastest delivery it saw).
        age = self._output_age.update(time.monotonic(), ts)
        return ControllerState(runtime_state=int(r.getRuntimeState()), safety_bits=int(r.getSafetyStatusBits()),
                               robot_bits=int(r.getRobotStatus()), timestamp=ts, stale_s=age)

    def _emit(self, kind: str, detail) -> None:
        listener = self.on_event
        if listener is not None:
            listener(kind, detail)

    def _judge(self, state: ControllerState) -> list:
        """Hold (or give up on) the robot as the controller's state demands; the events to report."""
        events, verdict = [], assess(state, self.period)
        if state.protective_stop and not self._pstop:
            self.protective_stops += 1
            self._expect_restart = True  # a protective stop ends the program
            events.append(("protective_stop", {"safety_bits": state.safety_bits}))
        if state.emergency_stop and not self._estop:
            events.append(("emergency_stop", {"safety_bits": state.safety_bits}))
        self._pstop, self._estop = state.protective_stop, state.emergency_stop
        if verdict.code == "stale":
            self._expect_restart = True  # no kicks while stale: the watchdog may end the program
        if (verdict.code == "not_playing" and state.runtime_state == RUNTIME_STOPPED and not self._expect_restart
                and self._fatal_reason is None):
            self._fatal_reason = ("the control script was stopped from outside the bridge (the pendant's Stop, "
                                  "or another program)")
        if verdict.kind == "abort":
            self._fatal_reason = verdict.reason
        was = self._hold_reason
        self._hold_reason = None if verdict.kind == "move" else verdict.reason
        self._hold_code = verdict.code
        if self._hold_reason is not None and was is None:
            stale = verdict.code == "stale"
            self.stale_stops += int(stale)
            self._held, self._segment = True, None
            if not stale:  # servoStop waits for the script's answer, which a stale output never brings
                self._kick()
                self._control.servoStop(SERVO_STOP_DECELERATION)
            events.append(("hold", {"reason": self._hold_reason}))
        return events

    def _run(self) -> None:
        control = self._control
        last_servo = None
        self.realtime = make_realtime("the RTDE servo loop")
        deadline = time.monotonic()
        try:
            while not self._closing.is_set():
                now = time.monotonic()
                events = []
                if last_servo is not None and now - last_servo > MISSED_DEADLINE_PERIODS * self.period:
                    self.missed_deadlines += 1
                    self.stalls += int(now - last_servo > self.period + self.lookahead)
                    events.append(("missed_deadline", {"late_s": now - last_servo - self.period,
                                                       "count": self.missed_deadlines, "stalls": self.stalls}))
                sent = False
                with self._lock:
                    # judged after the lock: a stop() in another thread may have held it long
                    if self._last_kick is not None and time.monotonic() - self._last_kick > 0.5 / self.watchdog_frequency:
                        self._expect_restart = True  # kicks stalled: the watchdog may have ended the program
                    state = self._read_state()
                    events += self._judge(state)
                    if state.stale_s <= 2.0 * self.period:
                        self._kick()
                    pose = None if (self._held or self._shut or self._closing.is_set()) else self._next_pose(now)
                    if pose is not None:
                        ok = control.servoL(pose.tolist(), self.speed, self.acceleration, self.period,
                                            self.lookahead, self.gain)
                        if ok is False:
                            # The controller did not take it (paused, stopped): hold where the
                            # robot is; resume() resynchronises from the actual pose.
                            self.servo_false += 1
                            self._refused = "servoL returned False (the program is not running)"
                            self._held, self._segment = True, None
                            events.append(("servo_refused", {"count": self.servo_false}))
                        else:
                            step = float(np.linalg.norm(pose[:3] - self._commanded[:3]))
                            self.max_step_mm = max(self.max_step_mm, 1000.0 * step)
                            self._commanded, sent = pose, True
                last_servo = now if sent else None
                for kind, detail in events:  # outside the lock: listeners may call stop()
                    self._emit(kind, detail)
                # The next deadline; after a stall, one period from now (never a burst).
                deadline = max(deadline + self.period, time.monotonic())
                self._closing.wait(max(0.0, deadline - time.monotonic()))
        except BaseException as e:  # anything, even from a listener: the loop must not die quietly
            self.error = e
        finally:
            self._shutdown()
        if self.error is not None:
            self._emit("fault", one_line(self.error))

