"""A fast stand-in for a UR controller behind ur-rtde's three Python interfaces, for unit
tests of the bridge's robot path without sockets.

The controller is `cbl ursim`'s own (cbl.ursim.controller.URController on a
KinematicPlant), stepped every servo period in wall-clock time by a thread, so the stand-in
behaves as `cbl ursim` does: the TCP lags the servo target (lookahead and gain), a paused
or stopped program makes servoL return False, a protective stop ends the program, the
RTDE watchdog stops it, and `freeze()` makes the receive interface's data (its timestamp
included) stop changing. The interfaces are `tests/ur_rtde_spec.spec_class` of the genuine
classes: every call is checked against the real bindings' signatures, and a call this
stand-in does not model raises. `calls` records (monotonic time, name, args) of every
call but the per-cycle reads.
"""
from __future__ import annotations

import datetime
import threading
import time

import dashboard_client
import numpy as np
import rtde_control
import rtde_receive

from cbl.ursim.controller import PLAYING, STOPPED, URController
from cbl.ursim.plant import KinematicPlant
from cbl_core import ur5_kinematics as kin
from ur_rtde_spec import spec_class

ControlSpec = spec_class(rtde_control.RTDEControlInterface)
ReceiveSpec = spec_class(rtde_receive.RTDEReceiveInterface)
DashboardSpec = spec_class(dashboard_client.DashboardClient)

# tool0 above the table in front of the robot, pointing down (the tasks' start region).
START_POSE = np.array([0.45, 0.05, 0.30, np.pi, 0.0, 0.0])
Q_START = kin.nearest_ik(START_POSE, np.array([np.pi, -1.6, 2.0, -1.9, -1.57, -1.7]))[0]
QUIET = {"initPeriod", "waitPeriod", "getTimestamp", "getRuntimeState", "getSafetyStatusBits", "getRobotStatus",
         "kickWatchdog", "getActualTCPPose", "getActualQ", "isProtectiveStopped", "isEmergencyStopped"}
WATCHDOG_INPUT = "watchdog"  # the stand-in's name for what kickWatchdog writes


class StandInUR:
    """`control(host, frequency)`, `receive(host, frequency)` and `dashboard(host)` are the
    backend's factories. `fail_on[name]` makes that call raise, `delay_on[name]` makes its
    next call take that long; `servo_false` forces servoL to return False."""

    def __init__(self, q=Q_START, model="ur5", tcp_offset=None, polyscope=None):
        self.plant = KinematicPlant(q)
        self.ctrl = URController(self.plant, model=model, tcp_offset=tcp_offset)
        self.polyscope = polyscope or self.ctrl.model.polyscope
        self.calls, self.fail_on, self.delay_on = [], {}, {}
        self._frozen = None
        self.t0 = time.monotonic()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ the controller
    def _run(self) -> None:
        dt, deadline = self.ctrl.dt, time.monotonic()
        while not self._stop.is_set():
            deadline = max(deadline + dt, time.monotonic() - dt)
            time.sleep(max(0.0, deadline - time.monotonic()))
            self.ctrl.step()

    def _program(self) -> None:
        class Script:  # ur-rtde's control script: the commands arrive by method, not registers
            def step(self, controller):
                pass
        self.ctrl.start_program(Script(), Script)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)

    @property
    def pose(self) -> np.ndarray:
        """tool0's actual pose."""
        return np.asarray(self.ctrl.snapshot()["actual_TCP_pose"], float)

    @property
    def q(self) -> np.ndarray:
        return self.plant.joints()

    @property
    def protective(self) -> bool:
        return self.ctrl.protective

    @protective.setter
    def protective(self, on: bool) -> None:
        """A protective stop (the program ends), or the operator unlocking it."""
        self.ctrl.protective_stop() if on else self.ctrl.unlock_protective_stop()

    @property
    def emergency(self) -> bool:
        return self.ctrl.estop

    @emergency.setter
    def emergency(self, on: bool) -> None:
        self.ctrl.emergency_stop(on)

    def freeze(self, seconds: float) -> None:
        """The controller's RTDE output stops for `seconds`: every read returns the last data."""
        self._frozen = (time.monotonic() + seconds, self.ctrl.snapshot(), time.monotonic() - self.t0)

    def _state(self) -> dict:
        if self._frozen is not None:
            until, snap, _ = self._frozen
            if time.monotonic() < until:
                return snap
            self._frozen = None
        return self.ctrl.snapshot()

    def record(self, name, *args):
        if name not in QUIET:
            self.calls.append((time.monotonic(), name, args))
        if name in self.fail_on:
            raise self.fail_on[name]
        delay = self.delay_on.pop(name, 0.0)
        if delay:
            time.sleep(delay)

    def names(self):
        return [c[1] for c in self.calls]

    def of(self, name):
        return [c for c in self.calls if c[1] == name]

    def wait_for(self, predicate, timeout=10.0):
        end = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > end:
                return False
            time.sleep(0.002)
        return True

    # ------------------------------------------------------------------ the factories
    def control(self, hostname, frequency=-1.0, **kw):
        return ControlSpec(_Control(self), hostname, frequency, **kw)

    def receive(self, hostname, frequency=-1.0, **kw):
        return ReceiveSpec(_Receive(self), hostname, frequency, **kw)

    def dashboard(self, hostname, port=29999):
        return DashboardSpec(_Dashboard(self), hostname, port)


class _Control:
    def __init__(self, ur: StandInUR):
        self.ur, self.c = ur, ur.ctrl
        self.servo_false = False

    def constructed(self, name, args):
        self.ur.record(name, args["hostname"], args["frequency"])
        self.dt = 1.0 / (args["frequency"] if args["frequency"] > 0 else self.c.model.frequency)
        if self.c.runtime_state != PLAYING:
            self.ur._program()  # the constructor uploads the control script and starts it

    def _running(self) -> bool:
        # ur-rtde's sendCommand: False while the program is stopped, not running, or stopped by safety
        return self.c.runtime_state == PLAYING and not (self.c.protective or self.c.estop)

    def initPeriod(self):
        self.ur.record("initPeriod")
        return datetime.timedelta(seconds=time.monotonic())

    def waitPeriod(self, t_cycle_start):
        self.ur.record("waitPeriod")
        remaining = t_cycle_start.total_seconds() + self.dt - time.monotonic()
        if remaining > 0:
            time.sleep(remaining)

    def servoL(self, pose, speed, acceleration, time_, lookahead_time, gain):
        self.ur.record("servoL", pose, speed, acceleration, time_, lookahead_time, gain)
        if self.servo_false or not self._running():
            return False
        return bool(self.c.servo_l(pose, lookahead_time, gain))

    def servoStop(self, a=10.0):
        self.ur.record("servoStop", a)
        if not self._running():
            return False
        self.c.stop_motion(a)
        return True

    def stopScript(self):
        self.ur.record("stopScript")
        self.c.stop_program("stopScript")

    def reuploadScript(self):
        self.ur.record("reuploadScript")
        if self.c.runtime_state != STOPPED:
            self.c.stop_program("reupload")
        self.ur._program()
        return self.c.runtime_state == PLAYING

    def setWatchdog(self, min_frequency=10.0):
        self.ur.record("setWatchdog", min_frequency)
        if not self._running():
            return False
        self.c.set_watchdog(WATCHDOG_INPUT, min_frequency, "stop")
        return True

    def kickWatchdog(self):
        self.ur.record("kickWatchdog")
        with self.c.lock:
            self.c.last_write[WATCHDOG_INPUT] = self.c.time
        return self._running()

    def getTCPOffset(self):
        self.ur.record("getTCPOffset")
        return [float(x) for x in self.c.arm.tcp]

    def isPoseWithinSafetyLimits(self, pose):
        return True

    def disconnect(self):
        self.ur.record("disconnect")


class _Receive:
    def __init__(self, ur: StandInUR):
        self.ur = ur

    def constructed(self, name, args):
        self.ur.record(name, args["hostname"], args["frequency"])

    def _get(self, key, name):
        self.ur.record(name)
        return self.ur._state()[key]

    def getActualTCPPose(self):
        return [float(x) for x in self._get("actual_TCP_pose", "getActualTCPPose")]

    def getTargetTCPPose(self):
        return [float(x) for x in self._get("target_TCP_pose", "getTargetTCPPose")]

    def getActualQ(self):
        return [float(x) for x in self._get("actual_q", "getActualQ")]

    def getTimestamp(self):
        # A real controller's output is fresh whatever the PC is doing (ur-rtde receives it
        # in its own C++ thread): the stand-in's clock is the wall clock, unless frozen.
        self.ur.record("getTimestamp")
        if self.ur._frozen is not None and time.monotonic() < self.ur._frozen[0]:
            return float(self.ur._frozen[2])
        return time.monotonic() - self.ur.t0

    def getRuntimeState(self):
        return int(self._get("runtime_state", "getRuntimeState"))

    def getSafetyStatusBits(self):
        return int(self._get("safety_status_bits", "getSafetyStatusBits"))

    def getRobotStatus(self):
        return int(self._get("robot_status_bits", "getRobotStatus"))

    def getRobotMode(self):
        return int(self._get("robot_mode", "getRobotMode"))

    def getSafetyMode(self):
        return int(self._get("safety_mode", "getSafetyMode"))

    def isProtectiveStopped(self):
        return bool(self._get("safety_status_bits", "isProtectiveStopped") & (1 << 2))

    def isEmergencyStopped(self):
        return bool(self._get("safety_status_bits", "isEmergencyStopped") & (1 << 7))

    def disconnect(self):
        self.ur.record("disconnect")


class _Dashboard:
    def __init__(self, ur: StandInUR):
        self.ur = ur

    def constructed(self, name, args):
        self.ur.record(name, args["hostname"])

    def connect(self, timeout_ms=2000):
        self.ur.record("dashboard.connect")

    def polyscopeVersion(self):
        return self.ur.polyscope

    def disconnect(self):
        pass

    def pause(self):
        self.ur.ctrl.pause("dashboard")

    def play(self):
        return self.ur.ctrl.play()


def make_backend(robot: StandInUR, **kw):
    """The bridge's RTDE backend on this stand-in (its three interfaces as the factories)."""
    from bridge.rtde_backend import RTDEBackend

    return RTDEBackend("ur5.test", control_factory=robot.control, receive_factory=robot.receive,
                       dashboard_factory=robot.dashboard, **kw)


def assert_ends_with_stop_then_script(robot: StandInUR) -> None:
    """Every way out of a session: servoStop, then stopScript once, and no servoL after."""
    names = [n for n in robot.names() if n in ("servoL", "servoStop", "stopScript")]
    assert names.count("stopScript") == 1, robot.names()[-12:]
    i = names.index("stopScript")
    assert i > 0 and names[i - 1] == "servoStop", names[-5:]
    assert "servoL" not in names[i:]
