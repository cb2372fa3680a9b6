"""The RTDE backend against stand-ins for ur-rtde's two interfaces (`FakeRTDEControl`,
`FakeRTDEReceive`: ur-rtde's method names, every call recorded with its time): the servo
rate and speed limits, servoL's exact arguments, every way out ending with servoStop then
stopScript, stop/resume, protective stops, missed deadlines and the missing ur-rtde error.
test_safety.py uses the same stand-ins."""
import sys
import time

import numpy as np
import pytest

from bridge.robot import NOT_INSTALLED, SERVO_STOP_DECELERATION, RTDEBackend
from bridge.safety import SafetyLimits, SafetyMonitor
from cbl_core import ur5_kinematics as kin
from cbl_core.errors import CBLError

# tool0 above the table in front of the robot, pointing down (the tasks' start region).
START_POSE = np.array([0.45, 0.05, 0.30, np.pi, 0.0, 0.0])
Q_START = kin.nearest_ik(START_POSE, np.array([np.pi, -1.6, 2.0, -1.9, -1.57, -1.7]))[0]
PERIOD = 1 / 125.0


class FakeUR5:
    """The robot behind the stand-ins: tool0 is wherever the last servoL put it; protective
    and emergency stops are flags. `calls` holds (monotonic time, name, args) of every call
    but the per-cycle ones (initPeriod, waitPeriod, the stop reads); `fail_on[name]` makes
    that call raise, `delay_on[name]` makes its next call take that long."""

    def __init__(self, q=Q_START):
        self.q = np.array(q, float)
        self.pose = kin.fk(self.q)
        self.protective = self.emergency = False
        self.calls, self.fail_on, self.delay_on = [], {}, {}
        self.stop_reads = 0  # isProtectiveStopped calls

    def record(self, name, *args):
        self.calls.append((time.monotonic(), name, args))
        if name in self.fail_on:
            raise self.fail_on[name]
        delay = self.delay_on.pop(name, 0.0)
        if delay:
            time.sleep(delay)

    def control(self, hostname, frequency=-1.0):
        return FakeRTDEControl(self, hostname, frequency)

    def receive(self, hostname, frequency=-1.0):
        return FakeRTDEReceive(self, hostname, frequency)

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


class FakeRTDEControl:
    """rtde_control.RTDEControlInterface(hostname, frequency): waitPeriod paces at frequency."""

    def __init__(self, robot, hostname, frequency=-1.0):
        self.robot, self.dt = robot, 1.0 / (frequency if frequency > 0 else 125.0)
        robot.record("RTDEControlInterface", hostname, frequency)

    def initPeriod(self):
        return time.monotonic()

    def waitPeriod(self, t_cycle_start):
        remaining = t_cycle_start + self.dt - time.monotonic()
        if remaining > 0:
            time.sleep(remaining)

    def servoL(self, pose, speed, acceleration, time_, lookahead_time, gain):
        self.robot.record("servoL", pose, speed, acceleration, time_, lookahead_time, gain)
        self.robot.pose = np.array(pose, float)

    def servoStop(self, a=10.0):
        self.robot.record("servoStop", a)
        return True

    def stopScript(self):
        self.robot.record("stopScript")

    def reuploadScript(self):
        self.robot.record("reuploadScript")
        return True

    def isPoseWithinSafetyLimits(self, pose):
        return True

    def disconnect(self):
        self.robot.record("disconnect")


class FakeRTDEReceive:
    """rtde_receive.RTDEReceiveInterface(hostname, frequency)."""

    def __init__(self, robot, hostname, frequency=-1.0):
        self.robot = robot
        robot.record("RTDEReceiveInterface", hostname, frequency)

    def getActualTCPPose(self):
        return list(self.robot.pose)

    def getActualQ(self):
        q, ok = kin.nearest_ik(self.robot.pose, self.robot.q)
        if ok:
            self.robot.q = q
        return list(self.robot.q)

    def isProtectiveStopped(self):
        self.robot.stop_reads += 1
        return self.robot.protective

    def isEmergencyStopped(self):
        return self.robot.emergency

    def getSafetyMode(self):
        return 3 if self.robot.protective else 1  # PROTECTIVE_STOP = 3, NORMAL = 1

    def disconnect(self):
        self.robot.record("disconnect")


def make_backend(robot, **kw):
    return RTDEBackend("ur5.test", control_factory=robot.control, receive_factory=robot.receive, **kw)


def assert_ends_with_stop_then_script(robot):
    names = [n for n in robot.names() if n in ("servoL", "servoStop", "stopScript")]
    assert names.count("stopScript") == 1, names
    i = names.index("stopScript")
    assert i > 0 and names[i - 1] == "servoStop", names[-5:]
    assert "servoL" not in names[i:]


# ---------------------------------------------------------------------------- the servo loop
def servo_for(seconds, target, robot=None, **kw):
    robot = robot or FakeUR5()
    with make_backend(robot, **kw) as backend:
        assert backend.servo_to(target)
        time.sleep(seconds)
    return robot, backend


def test_servo_rate_speed_limit_and_servol_arguments():
    target = START_POSE + [0.3, 0.1, -0.1, 0.0, 0.0, 0.0]
    target[3:] = kin.matrix_to_axis_angle(kin.axis_angle_to_matrix(START_POSE[3:]) @
                                           kin.axis_angle_to_matrix([0.0, 0.0, 0.8]))
    # The host is loaded (other processes, a hypervisor taking most of the CPU): a thread
    # can sleep 100 ms past its time. The median period judges the pacing; up to three
    # 0.5 s windows let a window ruined by such stalls be measured again.
    for attempt in range(3):
        robot, backend = servo_for(0.5, target)
        calls = robot.of("servoL")
        assert robot.stop_reads >= len(calls)  # the protective stop is read every cycle
        t = np.array([c[0] for c in calls])
        median = float(np.median(np.diff(t)))
        print(f"servoL: {len(calls)} calls in {t[-1] - t[0]:.3f} s, median period {median * 1e3:.3f} ms "
              f"({1 / median:.1f} Hz), max {np.max(np.diff(t)) * 1e3:.1f} ms")
        if abs(median - PERIOD) <= 0.2 * PERIOD:
            break
    assert abs(median - PERIOD) <= 0.2 * PERIOD
    assert backend.period == pytest.approx(PERIOD)
    for _, _, args in calls:  # servoL(pose, speed, acceleration, time, lookahead_time, gain)
        assert isinstance(args[0], list) and len(args[0]) == 6
        assert args[1:] == (0.25, 0.5, PERIOD, 0.1, 300.0)
    poses = np.array([START_POSE] + [c[2][0] for c in calls])
    dpos, drot = kin.pose_distance(poses[:-1], poses[1:])
    assert np.all(dpos <= 0.25 * PERIOD + 1e-9)
    assert np.all(drot <= backend.angular_speed * PERIOD + 1e-9)
    assert np.max(dpos) > 0.9 * 0.25 * PERIOD  # at the limit, not far below it
    # On the straight line to the target, position and rotation together.
    direction = (target[:3] - START_POSE[:3]) / np.linalg.norm(target[:3] - START_POSE[:3])
    moved = poses[-1, :3] - START_POSE[:3]
    assert np.linalg.norm(moved - direction * (moved @ direction)) < 1e-9
    frac_pos = np.linalg.norm(moved) / np.linalg.norm(target[:3] - START_POSE[:3])
    frac_rot = kin.pose_distance(START_POSE, poses[-1])[1] / kin.pose_distance(START_POSE, target)[1]
    assert frac_pos == pytest.approx(frac_rot, rel=1e-6)


def test_reaches_a_near_target_exactly_and_keeps_servoing_it():
    robot = FakeUR5()
    target = START_POSE + [0.0, 0.01, 0.0, 0.0, 0.0, 0.0]
    with make_backend(robot) as backend:
        backend.servo_to(target)
        assert robot.wait_for(lambda: len(robot.of("servoL")) > 10)
    last = [c[2][0] for c in robot.of("servoL")[-3:]]
    assert np.allclose(last, target)


# ---------------------------------------------------------------------------- ways out
def test_close_sends_servostop_then_stopscript_once():
    robot = FakeUR5()
    backend = make_backend(robot)
    backend.connect()
    backend.servo_to(START_POSE + [0.1, 0, 0, 0, 0, 0])
    assert robot.wait_for(lambda: len(robot.of("servoL")) > 3)
    backend.close()
    backend.close()  # idempotent
    assert_ends_with_stop_then_script(robot)
    assert robot.of("servoStop")[-1][2] == (SERVO_STOP_DECELERATION,)
    n = len(robot.calls)
    time.sleep(0.05)
    assert len(robot.calls) == n  # the loop is gone
    with pytest.raises(CBLError, match="closed"):
        backend.servo_to(START_POSE)


@pytest.mark.parametrize("exc", [RuntimeError("the policy crashed"), KeyboardInterrupt()])
def test_context_manager_exited_by_an_exception(exc):
    robot = FakeUR5()
    with pytest.raises(type(exc)):
        with make_backend(robot) as backend:
            backend.servo_to(START_POSE + [0.1, 0, 0, 0, 0, 0])
            assert robot.wait_for(lambda: len(robot.of("servoL")) > 3)
            raise exc
    assert_ends_with_stop_then_script(robot)


def test_an_exception_in_the_servo_loop_stops_the_robot():
    robot = FakeUR5()
    events = []
    backend = make_backend(robot)
    backend.on_event = lambda kind, detail: events.append((kind, detail))
    backend.connect()
    robot.fail_on["servoL"] = RuntimeError("RTDE connection lost")
    backend.servo_to(START_POSE + [0.1, 0, 0, 0, 0, 0])
    assert robot.wait_for(lambda: "stopScript" in robot.names())
    assert_ends_with_stop_then_script(robot)
    assert robot.wait_for(lambda: events)
    assert events == [("fault", "RuntimeError: RTDE connection lost")]
    with pytest.raises(CBLError, match="servo loop stopped: RuntimeError: RTDE connection lost"):
        backend.servo_to(START_POSE)
    backend.close()
    assert robot.names().count("stopScript") == 1


def test_an_abort_stops_at_once_and_ends_the_script(tmp_path):
    robot = FakeUR5()
    with make_backend(robot) as backend:
        monitor = SafetyMonitor(SafetyLimits(), backend, tmp_path / "run.jsonl")
        backend.servo_to(START_POSE + [0.1, 0, 0, 0, 0, 0])
        assert robot.wait_for(lambda: len(robot.of("servoL")) > 3)
        t0 = time.monotonic()
        monitor.abort("operator")
        assert robot.of("servoStop")[0][0] - t0 < PERIOD
        assert_ends_with_stop_then_script(robot)
    assert robot.names().count("stopScript") == 1


def test_a_failed_connection_is_one_line_and_cleans_up():
    robot = FakeUR5()

    def refuse(hostname, frequency):
        raise RuntimeError("One of the RTDE input registers are already in use!\nmore detail")

    backend = RTDEBackend("ur5.test", control_factory=refuse, receive_factory=robot.receive)
    with pytest.raises(CBLError) as e:
        with backend:
            pass
    assert str(e.value) == ("cannot connect to the UR5 at ur5.test: RuntimeError: One of the RTDE input "
                            "registers are already in use!")
    assert robot.names() == ["RTDEReceiveInterface", "disconnect"]


def test_without_ur_rtde_connect_says_how_to_install(monkeypatch):
    # Not installed here; the None entries make sure of it wherever the test runs.
    monkeypatch.setitem(sys.modules, "rtde_control", None)
    monkeypatch.setitem(sys.modules, "rtde_receive", None)
    with pytest.raises(ImportError):
        import rtde_control  # noqa: F401
    backend = RTDEBackend("192.0.2.1")  # constructing it needs no ur-rtde
    with pytest.raises(CBLError) as e:
        backend.connect()
    assert str(e.value) == "ur-rtde is not installed: pip install 'cbl[robot]' (ur-rtde)" == NOT_INSTALLED
    assert "\n" not in str(e.value)
    backend.close()


@pytest.mark.parametrize("kw, word", [
    ({"frequency": 0}, "frequency"), ({"frequency": 1001}, "frequency"),
    ({"frequency": "fast"}, "frequency"), ({"speed": 0}, "speed"), ({"speed": 3.5}, "speed"),
    ({"speed": float("nan")}, "speed"), ({"acceleration": -1}, "acceleration"),
    ({"acceleration": 41}, "acceleration"), ({"lookahead": 0.01}, "lookahead"),
    ({"lookahead": 0.3}, "lookahead"), ({"gain": 50}, "gain"), ({"gain": 2500}, "gain"),
    ({"angular_speed": 0}, "angular_speed")])
def test_constructor_values_are_checked(kw, word):
    with pytest.raises(CBLError) as e:
        RTDEBackend("ur5.test", **kw)
    assert word in str(e.value) and "\n" not in str(e.value)
    RTDEBackend("ur5.test", frequency=500, speed=3.0, acceleration=40, lookahead=0.03, gain=2000)  # edges


# ---------------------------------------------------------------------------- stop, p-stop, deadlines
def test_stop_holds_within_a_period_until_resume():
    robot = FakeUR5()
    with make_backend(robot) as backend:
        backend.servo_to(START_POSE + [0.1, 0, 0, 0, 0, 0])
        assert robot.wait_for(lambda: len(robot.of("servoL")) > 5)
        t0 = time.monotonic()
        backend.stop()
        t_stop = robot.of("servoStop")[0][0]
        assert t_stop - t0 < PERIOD
        assert not backend.servo_to(START_POSE)  # held: ignored
        time.sleep(0.05)
        assert all(c[0] < t_stop for c in robot.of("servoL"))
        held_at = robot.pose.copy()
        assert backend.resume()
        target = held_at + [0.0, 0.01, 0, 0, 0, 0]
        assert backend.servo_to(target)
        assert robot.wait_for(lambda: np.allclose(robot.pose, target))
        after = [c for c in robot.of("servoL") if c[0] > t_stop]
        # Resumed from where the robot stood, within the speed limit.
        assert np.linalg.norm(np.array(after[0][2][0][:3]) - held_at[:3]) <= 0.25 * PERIOD + 1e-9


def test_a_protective_stop_stops_commanding_and_is_reported():
    robot = FakeUR5()
    events = []
    with make_backend(robot) as backend:
        backend.on_event = lambda kind, detail: events.append((kind, detail))
        backend.servo_to(START_POSE + [0.1, 0, 0, 0, 0, 0])
        assert robot.wait_for(lambda: len(robot.of("servoL")) > 3)
        robot.protective = True
        assert robot.wait_for(lambda: backend.protective_stopped())
        assert events == [("protective_stop", {"safety_mode": 3})] and backend.protective_stops == 1
        time.sleep(0.05)
        assert all(c[0] < robot.of("servoStop")[0][0] for c in robot.of("servoL"))
        assert not backend.resume() and not backend.servo_to(START_POSE)
        robot.protective = False
        assert robot.wait_for(lambda: not backend.protective_stopped())
        assert backend.resume()  # after the operator cleared it on the pendant
        assert "reuploadScript" in robot.names()
        assert backend.servo_to(robot.pose + [0, 0.005, 0, 0, 0, 0])
        n = len(robot.of("servoL"))
        assert robot.wait_for(lambda: len(robot.of("servoL")) > n)


def test_an_overrun_cycle_counts_a_missed_deadline():
    robot = FakeUR5()
    events = []
    with make_backend(robot) as backend:
        backend.on_event = lambda kind, detail: events.append(kind)
        backend.servo_to(START_POSE + [0.1, 0, 0, 0, 0, 0])
        assert robot.wait_for(lambda: len(robot.of("servoL")) > 3)
        before = backend.missed_deadlines
        robot.delay_on["servoL"] = 4 * PERIOD
        # the count rises before the listener hears of it (outside the loop's lock): wait for both
        assert robot.wait_for(lambda: backend.missed_deadlines > before and "missed_deadline" in events)


def test_servo_to_takes_only_six_finite_numbers():
    robot = FakeUR5()
    with make_backend(robot) as backend:
        for bad in ([0, 0, 0], [0, 0, 0, 0, 0, float("nan")]):
            with pytest.raises(CBLError, match="6 finite numbers"):
                backend.servo_to(bad)
