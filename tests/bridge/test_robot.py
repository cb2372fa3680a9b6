"""The RTDE backend against the UR stand-in (ur_standin.py: cbl ursim's controller behind
ur-rtde's interfaces, every call checked against the genuine bindings' signatures): the
servo rate and servoL's arguments, waypoints executed in the skill's time with the TCP
lagging, a paused program (servoL False) held and resumed from the actual pose, protective
stops, the watchdog, stale output, the checks at connect, and every way out ending with
servoStop then stopScript. test_safety.py uses the same stand-in."""
import sys
import time

import numpy as np
import pytest

from bridge.rtde_backend import NOT_INSTALLED, SERVO_STOP_DECELERATION, RTDEBackend
from bridge.safety import SafetyLimits, SafetyMonitor
from cbl_core import ur5_kinematics as kin
from cbl_core.errors import CBLError
from ur_standin import START_POSE, StandInUR, assert_ends_with_stop_then_script, make_backend

PERIOD = 1 / 125.0
WAYPOINT = 0.05  # s, the skill's period


@pytest.fixture
def ur():
    robot = StandInUR()
    yield robot
    robot.close()


def line(start, direction, speed, n, dt=WAYPOINT):
    """n waypoints from start along direction at speed (m/s), dt apart."""
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    out = np.repeat(np.asarray(start, float)[None], n, 0)
    out[:, :3] += np.outer(np.arange(1, n + 1) * speed * dt, d)
    return out


def send(backend, waypoints, dt=WAYPOINT):
    """Each waypoint one period after the last, on deadlines (the session's pacing)."""
    t = time.monotonic()
    for w in waypoints:
        assert backend.servo_to(w)
        t += dt
        time.sleep(max(0.0, t - time.monotonic()))


# ---------------------------------------------------------------------------- the servo loop
def test_servo_rate_speed_limit_and_servol_arguments(ur):
    target = START_POSE + [0.3, 0.1, -0.1, 0.0, 0.0, 0.0]
    target[3:] = kin.matrix_to_axis_angle(kin.axis_angle_to_matrix(START_POSE[3:]) @
                                           kin.axis_angle_to_matrix([0.0, 0.0, 0.8]))
    # The loop's cadence on this host is measured by `cbl bench robot`; here, what it sends.
    n0 = len(ur.of("servoL"))
    with make_backend(ur) as backend:
        assert backend.servo_to(target)  # far: the loop's own speed limit binds
        time.sleep(0.5)
    calls = ur.of("servoL")[n0:]
    assert len(calls) >= 10  # the loop runs (62 periods in 0.5 s, but the host may stall it)
    for _, _, args in calls:  # servoL(pose, speed, acceleration, time, lookahead_time, gain)
        assert isinstance(args[0], list) and len(args[0]) == 6
        assert args[1:] == (0.25, 0.5, PERIOD, 0.1, 300)
    poses = np.array([c[2][0] for c in calls])
    dpos, drot = kin.pose_distance(poses[:-1], poses[1:])
    assert np.all(dpos <= 0.25 * PERIOD + 1e-9) and np.all(drot <= backend.angular_speed * PERIOD + 1e-9)
    assert np.max(dpos) > 0.9 * 0.25 * PERIOD  # at the limit, not far below it
    assert backend.max_step_mm <= 1000 * 0.25 * PERIOD + 1e-6


def test_waypoints_run_in_the_skills_time_and_the_tcp_lags(ur):
    """1 s of waypoints at 0.1 m/s: the commanded pose reaches each one period after it
    came, so the motion takes the skill's time; the actual TCP trails it (lookahead)."""
    with make_backend(ur) as backend:
        start = backend.tcp_pose()
        path = line(start, [0, 1, 0], 0.1, 20)
        t0 = time.monotonic()
        send(backend, path)
        sent = time.monotonic() - t0
        lag = float(np.linalg.norm(backend.commanded_pose()[:3] - ur.pose[:3]))
        assert ur.wait_for(lambda: np.linalg.norm(ur.pose[:3] - path[-1, :3]) < 1e-4, timeout=3.0)
        settled = time.monotonic() - t0
    print(f"20 waypoints in {sent:.3f} s; TCP {1000 * lag:.1f} mm behind the command at 0.1 m/s; "
          f"settled {settled - sent:.3f} s after the last; {backend.missed_deadlines} missed deadlines")
    assert 0.003 < lag < 0.05  # trails: about the lookahead (0.1 s) times the speed, more after a stall
    assert backend.servo_false == 0  # missed deadlines depend on this host's load: printed, not asserted


def test_a_paused_program_holds_and_resumes_from_the_actual_pose_without_a_jump(ur):
    """The pendant's pause mid-motion: servoL returns False, the backend holds and counts it;
    after play, motion resumes from where the robot stands, never a step over the limit."""
    events = []
    with make_backend(ur) as backend:
        backend.on_event = lambda kind, detail: events.append(kind)
        path = line(backend.tcp_pose(), [1, 0, 0], 0.25, 12)
        send(backend, path[:6])
        ur.ctrl.pause("pendant")
        assert ur.wait_for(lambda: backend.hold_reason() is not None, timeout=1.0)
        for w in path[6:]:  # the caller keeps going: every waypoint is refused
            assert not backend.servo_to(w)
        time.sleep(0.3)
        assert backend.hold_reason() and not backend.resume()  # still paused: the bridge never presses play
        ur.ctrl.play()
        assert ur.wait_for(backend.resume, timeout=2.0)
        resumed_from = backend.commanded_pose()
        assert np.linalg.norm(resumed_from[:3] - ur.pose[:3]) < 0.002
        n = len(ur.of("servoL"))
        send(backend, [path[-1]])
        assert ur.wait_for(lambda: len(ur.of("servoL")) > n + 3)
    first = np.array(ur.of("servoL")[n][2][0])
    assert np.linalg.norm(first[:3] - resumed_from[:3]) <= 0.25 * PERIOD + 1e-9
    assert backend.max_step_mm <= 1000 * 0.25 * PERIOD + 1e-6
    assert "hold" in events


def test_servol_returning_false_is_counted_held_and_resynchronised(ur):
    with make_backend(ur) as backend:
        send(backend, line(backend.tcp_pose(), [0, 1, 0], 0.1, 4))
        standin = backend._control._standin
        standin.servo_false = True  # the controller refuses it for a reason the state does not show
        # The loop goes on sending the last waypoint every cycle: the refusal may come before
        # this one is handed over (then it is refused: held).
        backend.servo_to(backend.commanded_pose() + [0, 0.01, 0, 0, 0, 0])
        assert ur.wait_for(lambda: backend.servo_false >= 1)
        assert not backend.servo_to(backend.commanded_pose())
        assert "servoL returned False" in backend.hold_reason()
        standin.servo_false = False
        assert backend.resume() and backend.hold_reason() is None
        assert np.linalg.norm(backend.commanded_pose()[:3] - ur.pose[:3]) < 1e-3


# ---------------------------------------------------------------------------- controller states
def test_a_protective_stop_holds_is_reported_and_needs_the_script_again(ur):
    events = []
    with make_backend(ur) as backend:
        backend.on_event = lambda kind, detail: events.append(kind)
        backend.servo_to(START_POSE + [0.1, 0, 0, 0, 0, 0])
        assert ur.wait_for(lambda: len(ur.of("servoL")) > 3)
        ur.protective = True
        assert ur.wait_for(lambda: backend.protective_stopped())
        assert ur.wait_for(lambda: "protective_stop" in events) and backend.protective_stops == 1
        t_stop = time.monotonic()
        time.sleep(0.05)
        assert all(c[0] < t_stop for c in ur.of("servoL"))
        assert not backend.resume() and not backend.servo_to(START_POSE)
        ur.protective = False  # the operator unlocks it on the pendant
        assert ur.wait_for(lambda: not backend.protective_stopped())
        assert backend.resume()
        assert "reuploadScript" in ur.names() and ur.names().count("setWatchdog") == 2
        assert backend.servo_to(ur.pose + [0, 0.005, 0, 0, 0, 0])
        n = len(ur.of("servoL"))
        assert ur.wait_for(lambda: len(ur.of("servoL")) > n)


def test_a_safeguard_stop_holds_until_released(ur):
    with make_backend(ur) as backend:
        ur.ctrl.safeguard_stop(True)
        assert ur.wait_for(lambda: backend.hold_reason() == "safeguard stop")
        assert not backend.resume()
        ur.ctrl.safeguard_stop(False)
        assert ur.wait_for(backend.resume, timeout=2.0)


def test_an_emergency_stop_is_fatal(ur):
    with make_backend(ur) as backend:
        ur.emergency = True
        assert ur.wait_for(lambda: backend.fatal_reason() is not None)
        assert "emergency stop" in backend.fatal_reason() and backend.emergency_stopped()


def test_stale_output_holds_within_two_periods_without_waiting_on_the_script(ur):
    """The controller's RTDE output stops: within two periods (plus one cycle to see it) no
    servoL goes out, no blocking servoStop is tried, and the kicks stop, so the controller's
    own watchdog stops the program."""
    with make_backend(ur) as backend:
        path = line(backend.tcp_pose(), [0, 1, 0], 0.1, 40)
        backend.servo_to(path[-1])
        assert ur.wait_for(lambda: len(ur.of("servoL")) > 3)
        stops = len(ur.of("servoStop"))
        t0 = time.monotonic()
        ur.freeze(0.9)  # longer than the watchdog's 0.5 s
        assert ur.wait_for(lambda: backend.hold_reason() is not None, timeout=1.0)
        detected = time.monotonic() - t0
        sent_after = [c for c in ur.of("servoL") if c[0] > t0 + 3 * PERIOD + 0.01]
        assert "stale" in backend.hold_reason() and backend.stale_stops == 1
        assert len(ur.of("servoStop")) == stops
        assert ur.wait_for(lambda: ur.ctrl.stats["watchdog_expiries"] == 1, timeout=1.5)
    print(f"stale output held after {1000 * detected:.0f} ms")
    assert detected < 0.5  # before the controller's own watchdog (0.5 s) would stop it; how soon: cbl bench robot
    assert sent_after == []


def test_a_frozen_bridge_is_stopped_by_the_controllers_watchdog(ur):
    with make_backend(ur) as backend:
        assert ur.of("setWatchdog")[0][2] == (2.0,)
        time.sleep(0.8)
        assert ur.ctrl.program_running  # kicked every cycle
        ur.delay_on["kickWatchdog"] = 0.9  # the servo loop freezes for 0.9 s
        assert ur.wait_for(lambda: ur.ctrl.stats["watchdog_expiries"] == 1, timeout=1.5)
        assert not ur.ctrl.program_running
        assert ur.wait_for(lambda: backend.hold_reason() is not None, timeout=1.0)


# ---------------------------------------------------------------------------- connect
@pytest.mark.parametrize("setup, words", [
    (dict(tcp_offset=[0, 0, 0.15, 0, 0, 0]), "TCP offset is [0.0, 0.0, 0.15"),
    (dict(model="ur5e"), "not a UR5 (a UR5e?)"),
    (dict(polyscope="URSoftware 3.15.8.106339 (Nov 15 2022)", freq=500.0), "more than a CB-series controller serves"),
    (dict(power_off=True), "not running (robot mode 3"),
])
def test_connect_refuses_a_wrong_robot_in_one_line(setup, words):
    freq, power_off = setup.pop("freq", 125.0), setup.pop("power_off", False)
    robot = StandInUR(**setup)
    try:
        if power_off:
            robot.ctrl.power(False)
        with pytest.raises(CBLError) as e:
            with make_backend(robot, frequency=freq):
                pass
        assert words in str(e.value) and "\n" not in str(e.value)
        assert "servoL" not in robot.names()
    finally:
        robot.close()


def test_a_ur5e_at_500_hz_passes_the_frequency_check():
    robot = StandInUR(polyscope="URSoftware 5.11.0.108249 (Feb 21 2023)")  # UR5 kinematics, e-Series controller
    try:
        with make_backend(robot, frequency=500.0) as backend:
            assert backend.controller == {"model": "UR5", "version": "5.11.0", "series": "e-Series",
                                          "frequency": 500.0}
    finally:
        robot.close()


def test_a_failed_connection_is_one_line_and_cleans_up(ur):
    def refuse(hostname, frequency, **kw):
        raise RuntimeError("One of the RTDE input registers are already in use!\nmore detail")

    backend = RTDEBackend("ur5.test", control_factory=refuse, receive_factory=ur.receive,
                          dashboard_factory=ur.dashboard)
    with pytest.raises(CBLError) as e:
        with backend:
            pass
    assert str(e.value) == ("cannot connect to the UR5 at ur5.test: RuntimeError: One of the RTDE input "
                            "registers are already in use!")
    assert ur.names() == ["DashboardClient", "dashboard.connect", "RTDEReceiveInterface", "getRobotMode",
                          "getSafetyMode", "disconnect"]


def test_without_ur_rtde_connect_says_how_to_install(monkeypatch):
    for name in ("rtde_control", "rtde_receive", "dashboard_client"):
        monkeypatch.setitem(sys.modules, name, None)
    backend = RTDEBackend("192.0.2.1")  # constructing it needs no ur-rtde
    with pytest.raises(CBLError) as e:
        backend.connect()
    assert str(e.value) == "ur-rtde is not installed: pip install 'cbl[robot]' (ur-rtde)" == NOT_INSTALLED
    backend.close()


@pytest.mark.parametrize("kw, word", [
    ({"frequency": 0}, "frequency"), ({"frequency": 501}, "frequency"),
    ({"frequency": "fast"}, "frequency"), ({"speed": 0}, "speed"), ({"speed": 3.5}, "speed"),
    ({"speed": float("nan")}, "speed"), ({"acceleration": -1}, "acceleration"),
    ({"acceleration": 41}, "acceleration"), ({"lookahead": 0.01}, "lookahead"),
    ({"lookahead": 0.3}, "lookahead"), ({"gain": 50}, "gain"), ({"gain": 2500}, "gain"),
    ({"angular_speed": 0}, "angular_speed"), ({"waypoint_period": 0}, "waypoint_period"),
    ({"watchdog_frequency": 0}, "watchdog_frequency")])
def test_constructor_values_are_checked(kw, word):
    with pytest.raises(CBLError) as e:
        RTDEBackend("ur5.test", **kw)
    assert word in str(e.value) and "\n" not in str(e.value)
    RTDEBackend("ur5.test", frequency=500, speed=3.0, acceleration=40, lookahead=0.03, gain=2000)  # edges


# ---------------------------------------------------------------------------- ways out
def test_close_sends_servostop_then_stopscript_once(ur):
    backend = make_backend(ur)
    backend.connect()
    backend.servo_to(START_POSE + [0.1, 0, 0, 0, 0, 0])
    assert ur.wait_for(lambda: len(ur.of("servoL")) > 3)
    backend.close()
    backend.close()  # idempotent
    assert_ends_with_stop_then_script(ur)
    assert ur.of("servoStop")[-1][2] == (SERVO_STOP_DECELERATION,)
    n = len(ur.calls)
    time.sleep(0.05)
    assert len(ur.calls) == n  # the loop is gone
    with pytest.raises(CBLError, match="closed"):
        backend.servo_to(START_POSE)


@pytest.mark.parametrize("exc", [RuntimeError("the policy crashed"), KeyboardInterrupt()])
def test_context_manager_exited_by_an_exception(ur, exc):
    with pytest.raises(type(exc)):
        with make_backend(ur) as backend:
            backend.servo_to(START_POSE + [0.1, 0, 0, 0, 0, 0])
            assert ur.wait_for(lambda: len(ur.of("servoL")) > 3)
            raise exc
    assert_ends_with_stop_then_script(ur)


def test_an_exception_in_the_servo_loop_stops_the_robot(ur):
    events = []
    backend = make_backend(ur)
    backend.on_event = lambda kind, detail: events.append((kind, detail))
    backend.connect()
    ur.fail_on["servoL"] = RuntimeError("RTDE connection lost")
    backend.servo_to(START_POSE + [0.1, 0, 0, 0, 0, 0])
    assert ur.wait_for(lambda: "stopScript" in ur.names())
    assert_ends_with_stop_then_script(ur)
    assert ur.wait_for(lambda: events)
    assert events == [("fault", "RuntimeError: RTDE connection lost")]
    with pytest.raises(CBLError, match="servo loop stopped: RuntimeError: RTDE connection lost"):
        backend.servo_to(START_POSE)
    backend.close()
    assert ur.names().count("stopScript") == 1


def test_an_abort_stops_at_once_and_ends_the_script(ur, tmp_path):
    with make_backend(ur) as backend:
        monitor = SafetyMonitor(SafetyLimits(), backend, tmp_path / "run.jsonl")
        backend.servo_to(START_POSE + [0.1, 0, 0, 0, 0, 0])
        assert ur.wait_for(lambda: len(ur.of("servoL")) > 3)
        t0 = time.monotonic()
        monitor.abort("operator")
        assert t0 <= ur.of("servoStop")[0][0] <= time.monotonic()  # in the caller's own call
        assert_ends_with_stop_then_script(ur)
    assert ur.names().count("stopScript") == 1


def test_stop_holds_within_a_period_until_resume(ur):
    with make_backend(ur) as backend:
        backend.servo_to(START_POSE + [0.1, 0, 0, 0, 0, 0])
        assert ur.wait_for(lambda: len(ur.of("servoL")) > 5)
        t0 = time.monotonic()
        backend.stop()
        t_stop = ur.of("servoStop")[0][0]
        assert t0 <= t_stop <= time.monotonic()  # in the caller's own call
        assert not backend.servo_to(START_POSE)  # held: ignored
        time.sleep(0.05)
        assert all(c[0] < t_stop for c in ur.of("servoL"))
        assert backend.resume()
        held_at = ur.pose.copy()
        target = held_at + [0.0, 0.01, 0, 0, 0, 0]
        assert backend.servo_to(target)
        assert ur.wait_for(lambda: np.linalg.norm(ur.pose[:3] - target[:3]) < 1e-4)
        after = [c for c in ur.of("servoL") if c[0] > t_stop]
        # Resumed from where the robot stood, within the speed limit.
        assert np.linalg.norm(np.array(after[0][2][0][:3]) - held_at[:3]) <= 0.25 * PERIOD + 1e-3


def test_an_overrun_cycle_counts_a_missed_deadline(ur):
    events = []
    with make_backend(ur) as backend:
        backend.on_event = lambda kind, detail: events.append(kind)
        backend.servo_to(START_POSE + [0.1, 0, 0, 0, 0, 0])
        assert ur.wait_for(lambda: len(ur.of("servoL")) > 3)
        before = backend.missed_deadlines
        ur.delay_on["servoL"] = 4 * PERIOD
        assert ur.wait_for(lambda: backend.missed_deadlines > before and "missed_deadline" in events)


def test_servo_to_takes_only_six_finite_numbers(ur):
    with make_backend(ur) as backend:
        for bad in ([0, 0, 0], [0, 0, 0, 0, 0, float("nan")]):
            with pytest.raises(CBLError, match="6 finite numbers"):
                backend.servo_to(bad)
