"""The bridge's safety monitor with the real RTDE backend on the ur-rtde stand-ins of
test_robot.py: limits and overrides, refusals (workspace, speed, acceleration, IK, the HAP
envelope) read back from the JSON-lines run log, the marker watchdog, missed deadlines,
the operator key (through a real pseudo-terminal) and protective stops."""
import io
import json
import os
import termios
import time

import numpy as np
import pytest

from bridge.operator_key import OperatorKey
from bridge.safety import BridgeAbort, SafetyLimits, SafetyMonitor
from cbl_core import ur5_kinematics as kin
from cbl_core.errors import CBLError
from hap.roadmap import PoseConstraint
from ur_standin import START_POSE, StandInUR, assert_ends_with_stop_then_script, make_backend

DT = 0.1  # s, the policy's step
# Most tests run the servo loop at 10 Hz: this host's stalls (a thread can wake 100 ms
# late) would make a 125 Hz loop miss deadlines, and every miss rightly stops the robot.
SLOW = 10.0


@pytest.fixture
def rig(tmp_path):
    """make(limits=None, frequency=SLOW, log="run.jsonl", **monitor_kw) -> (robot, backend,
    monitor), connected."""
    made = []

    def make(limits=None, frequency=SLOW, log="run.jsonl", **kw):
        robot = StandInUR()
        backend = make_backend(robot, frequency=frequency)
        backend.connect()
        monitor = SafetyMonitor(limits or SafetyLimits(), backend, tmp_path / log, **kw)
        made.append((monitor, backend, robot))
        return robot, backend, monitor

    yield make
    for monitor, backend, robot in made:
        monitor.close()
        backend.close()
        robot.close()


def read_log(monitor):
    lines = monitor.log.path.read_text().splitlines()
    records = [json.loads(line) for line in lines]
    assert all({"time", "kind", "pose", "reason"} <= set(r) for r in records)
    return records


def fresh(monitor):
    monitor.feed_markers(time.monotonic(), {"end_effector": 0.0, "object": 0.01})


def steps(*offsets):
    """Poses from START_POSE, each offset (dx, dy, dz) from the one before."""
    out, p = [], START_POSE.copy()
    for d in offsets:
        p = p.copy()
        p[:3] += d
        out.append(p)
    return np.array(out)


# ---------------------------------------------------------------------------- limits
def test_limits_tighten_freely_and_loosen_only_by_override(rig):
    tight = SafetyLimits.from_dict({"max_speed": 0.1, "workspace_min": [0.25, -0.1, 0.1],
                                    "marker_max_age": 0.1})
    assert tight.max_speed == 0.1 and tight.workspace_min == (0.25, -0.1, 0.1) and tight.loosened == []
    with pytest.raises(CBLError, match="max_speed = 0.5 loosens the default 0.25; pass it as an explicit"):
        SafetyLimits.from_dict({"max_speed": 0.5})
    with pytest.raises(CBLError, match="loosens"):
        SafetyLimits(workspace_max=(0.68, 0.24, 0.9))
    loose = SafetyLimits.from_dict({"max_speed": 0.2}, overrides={"workspace_max": [0.8, 0.24, 0.56]})
    assert loose.loosened == ["workspace_max: (0.68, 0.24, 0.56) -> (0.8, 0.24, 0.56)"]
    _, _, monitor = rig(loose)
    records = read_log(monitor)
    assert records[0]["kind"] == "limits" and records[0]["limits"]["max_speed"] == 0.2
    assert [r["reason"] for r in records if r["kind"] == "override"] == loose.loosened
    for bad, words in [({"speed": 1}, "unknown safety limit 'speed'"),
                       ({"max_speed": -1}, "max_speed must be a positive number"),
                       ({"workspace_min": [0, 0]}, "workspace_min must be 3 finite numbers"),
                       ({"workspace_min": [0.7, 0, 0.1]}, "must be below workspace_max"),
                       ({"max_protective_stops": 1.5}, "whole number")]:
        with pytest.raises(CBLError, match=words) as e:
            SafetyLimits.from_dict(bad)
        assert "\n" not in str(e.value)
    with pytest.raises(CBLError, match="past the UR5's own"):  # no override passes the hardware
        SafetyLimits.from_dict({}, overrides={"joint_upper": [7.0] * 6})


# ---------------------------------------------------------------------------- refusals
def test_a_workspace_violation_is_refused_and_logged(rig):
    robot, backend, monitor = rig()
    fresh(monitor)
    poses = steps((0, 0, -0.01), (0, 0, -0.01), (0, 0, -0.01))
    poses[2, 2] = 0.05  # into the table
    poses[2, :2] = poses[1, :2]
    allowed, reason = monitor.check_batch(poses, dt=1.0)
    assert (allowed, reason) == (2, "outside the workspace box: z 0.050 < 0.08")
    last = read_log(monitor)[-1]
    assert last["kind"] == "refused" and last["index"] == 2 and last["reason"] == reason
    assert np.allclose(last["pose"], poses[2])
    assert not monitor.command(poses[2], dt=1.0)
    assert read_log(monitor)[-1]["kind"] == "refused"
    assert robot.of("servoL") == []  # a refused pose never reaches the robot


def test_speed_and_acceleration_violations_are_refused(rig):
    _, _, monitor = rig()
    fresh(monitor)
    assert monitor.check_batch(steps((0.01, 0, 0), (0.01, 0, 0), (0.05, 0, 0)), DT) == (
        2, "speed 0.500 m/s > 0.25 m/s")
    # From the robot's current TCP pose: the first pose is 10 cm away.
    assert monitor.check_batch(steps((0.1, 0, 0)), DT) == (0, "speed 1.000 m/s > 0.25 m/s")
    # +0.2 m/s then -0.2 m/s: 4 m/s^2.
    assert monitor.check_batch(steps((0.02, 0, 0), (-0.02, 0, 0)), DT) == (
        1, "acceleration 4.000 m/s^2 > 1.2 m/s^2")
    turned = START_POSE.copy()  # 0.2 rad about tool z in 0.1 s
    turned[3:] = kin.matrix_to_axis_angle(kin.axis_angle_to_matrix(START_POSE[3:]) @
                                          kin.axis_angle_to_matrix([0.0, 0.0, 0.2]))
    allowed, reason = monitor.check_batch([turned], DT)
    assert allowed == 0 and reason.startswith("angular speed 2.0")
    assert monitor.check_batch(steps((0.01, 0, 0), (0.01, 0.005, 0), (0.01, 0.01, 0)), DT) == (3, None)
    refusals = [r for r in read_log(monitor) if r["kind"] == "refused"]
    assert [r["index"] for r in refusals] == [2, 0, 1, 0]


def test_a_pose_far_out_of_reach_has_no_ik_solution(rig):
    wide = SafetyLimits(workspace_min=(-2.0, -2.0, -1.0), workspace_max=(2.0, 2.0, 2.0),
                        overrides=("workspace_min", "workspace_max"))
    _, _, monitor = rig(wide)
    fresh(monitor)
    far = START_POSE.copy()
    far[0] = 1.5
    # dt = 10 s keeps the speed within its limit: only the IK can refuse it.
    assert monitor.check_batch([START_POSE, far], dt=10.0) == (1, "no IK solution within the joint limits")
    assert read_log(monitor)[-1]["reason"] == "no IK solution within the joint limits"


def test_the_ik_follows_the_current_joints(rig):
    robot, _, _ = rig()

    def flipped_ik(poses, q_ref):  # the only solution: the shoulder turned half a turn
        q = np.array(robot.q) + [np.pi, 0, 0, 0, 0, 0]
        return np.broadcast_to(q, (len(poses), 1, 6)), np.ones((len(poses), 1), bool)

    _, _, monitor = rig(ik=flipped_ik)
    fresh(monitor)
    allowed, reason = monitor.check_batch(steps((0.01, 0, 0)), DT)
    assert allowed == 0 and reason.startswith("joint speed 31.42 rad/s > 3.14 rad/s")


def test_the_hap_envelope_refuses_through_a_callable_or_the_constraint(rig):
    _, _, monitor = rig(envelope=lambda poses: poses[:, 1] < 0.065)
    fresh(monitor)
    assert monitor.check_batch(steps((0, 0.005, 0), (0, 0.005, 0), (0, 0.01, 0)), DT) == (
        2, "outside the HAP envelope")
    constraint = PoseConstraint(np.array([START_POSE]), threshold=0.02, tool_margin=None)
    _, _, monitor = rig(envelope=constraint)
    fresh(monitor)
    assert monitor.check_batch(steps((0.01, 0, 0), (0.02, 0, 0)), DT) == (1, "outside the HAP envelope")

    def broken(poses):
        raise RuntimeError("roadmap not loaded")

    _, _, monitor = rig(envelope=broken)
    fresh(monitor)
    assert monitor.check_batch(steps((0.01, 0, 0)), DT) == (
        0, "HAP envelope check failed: RuntimeError: roadmap not loaded")


def test_commands_are_logged_and_reach_the_servo_loop(rig):
    robot, backend, monitor = rig()
    assert not monitor.command(START_POSE, DT)  # no markers yet
    assert read_log(monitor)[-1]["reason"] == "waiting for fresh markers"
    fresh(monitor)
    poses = steps((0.01, 0, 0), (0.01, 0, 0))
    assert monitor.check_batch(poses, DT) == (2, None)
    for p in poses:
        assert monitor.command(p)  # dt: the batch's
    assert robot.wait_for(lambda: np.linalg.norm(robot.pose[:3] - poses[-1][:3]) < 1e-4)  # the TCP lags, then arrives
    commands = [r for r in read_log(monitor) if r["kind"] == "command"]
    assert np.allclose([r["pose"] for r in commands], poses)


# ---------------------------------------------------------------------------- the watchdog
def test_stale_markers_stop_at_the_first_tick_after_they_go_stale(rig):
    robot, backend, monitor = rig()
    t0 = 1000.0
    monitor.feed_markers(t0, {"end_effector": 0.05, "object": 0.0})  # stale at t0 + 0.15
    assert monitor.command(steps((0.01, 0, 0))[0], DT)
    monitor.tick(t0 + 0.149)
    assert robot.of("servoStop") == []
    monitor.tick(t0 + 0.151)
    assert len(robot.of("servoStop")) == 1
    assert not monitor.command(steps((0.01, 0, 0))[0], DT)
    assert read_log(monitor)[-1]["reason"] == "markers stale: marker end_effector is 0.201 s old (> 0.2 s)"
    monitor.tick(t0 + 0.2)
    assert len(robot.of("servoStop")) == 1  # held: not stopped again and again
    monitor.feed_markers(t0 + 0.3, {"end_effector": 0.0, "object": 0.0})
    assert [r["kind"] for r in read_log(monitor)[-4:]] == ["command", "stop", "held", "resume"]
    assert monitor.command(robot.pose + [0, 0.01, 0, 0, 0, 0], DT)
    monitor.feed_markers(t0 + 0.4, {"end_effector": None, "object": 0.0})  # lost: stop at once
    assert len(robot.of("servoStop")) == 2
    assert read_log(monitor)[-1]["reason"] == "marker end_effector missing"


def test_stale_markers_are_stopped_by_the_watchdog_threads_first_tick_after(rig):
    """At 125 Hz with the watchdog thread: the servoStop comes from the first tick after the
    markers went stale, never before they did, with no tick between. How soon, on this
    host, is measured by `cbl bench robot` (a timing target is not a test). A trial that a
    stall of this host stopped first (a missed deadline) is run again."""
    latencies = []
    for trial in range(12):
        robot, backend, monitor = rig(SafetyLimits(marker_max_age=0.05), frequency=125.0,
                                      log=f"run{trial}.jsonl")
        ticks = []
        monitor.tick = lambda now, ticks=ticks, tick=monitor.tick: (ticks.append(now), tick(now))[1]
        monitor.start_watchdog()
        t_feed = time.monotonic()
        monitor.feed_markers(t_feed, {"end_effector": 0.0})
        accepted = monitor.command(steps((0.002, 0, 0))[0], DT)
        t_stale = t_feed + 0.05
        assert robot.wait_for(lambda: robot.of("servoStop"))
        monitor.close()
        stops = [r for r in read_log(monitor) if r["kind"] == "stop"]
        if not accepted or not stops[0]["reason"].startswith("markers stale"):
            continue
        t_stop = robot.of("servoStop")[0][0]
        first = min(t for t in ticks if t > t_stale)
        assert t_stale < first <= t_stop and not [t for t in ticks if first < t < t_stop]
        latencies.append(t_stop - t_stale)
        if len(latencies) == 3:
            break
    print("stale-to-servoStop latencies (ms):", [round(1e3 * x, 2) for x in latencies])
    assert latencies  # at least one trial of 12 that no stall of this host stopped first


def test_a_servo_stall_stops_until_fresh_markers(rig):
    """A gap over the controller's lookahead (0.1 s) left the robot standing off the path."""
    robot, backend, monitor = rig()
    fresh(monitor)
    assert monitor.command(steps((0.01, 0, 0))[0], DT)
    assert robot.wait_for(lambda: robot.of("servoL"))
    robot.delay_on["servoL"] = 3.0 / SLOW  # one cycle overruns by two periods of 0.1 s
    assert robot.wait_for(lambda: robot.of("servoStop"))
    assert backend.missed_deadlines >= 1 and backend.stalls >= 1
    assert not monitor.command(robot.pose, DT)
    assert read_log(monitor)[-1]["reason"].startswith("servo stall: a gap over the lookahead")
    fresh(monitor)
    assert monitor.command(robot.pose + [0, 0.005, 0, 0, 0, 0], DT)


def test_a_missed_deadline_within_the_lookahead_is_counted_not_stopped(rig):
    """At 125 Hz one cycle 32 ms late: the controller's lookahead smooths it and the step
    clamp bounds the catch-up, so the robot goes on (a stop would move it more). A trial
    in which this host stalled the loop past the lookahead (a real stall) is run again."""
    for trial in range(5):
        robot, backend, monitor = rig(frequency=125.0, log=f"run{trial}.jsonl")
        fresh(monitor)
        assert monitor.command(steps((0.01, 0, 0))[0], DT)
        assert robot.wait_for(lambda: len(robot.of("servoL")) > 2)
        robot.delay_on["servoL"] = 0.032
        assert robot.wait_for(lambda: backend.missed_deadlines >= 1)
        n = len(robot.of("servoL"))
        assert robot.wait_for(lambda: len(robot.of("servoL")) > n + 3)
        monitor.tick(time.monotonic())
        if backend.stalls == 0:
            break
    assert backend.stalls == 0 and robot.of("servoStop") == []
    assert monitor.holding is None and monitor.command(steps((0.01, 0, 0), (0.001, 0, 0))[1], DT)
    assert "stop" not in [r["kind"] for r in read_log(monitor)]


# ---------------------------------------------------------------------------- aborts
def test_the_operator_key_aborts_at_once_and_everything_after_is_refused(rig):
    robot, backend, monitor = rig()
    fresh(monitor)
    assert monitor.command(steps((0.01, 0, 0))[0], DT)
    key = OperatorKey(monitor)
    assert not key.handle("x") and robot.of("servoStop") == []
    t0 = time.monotonic()
    assert key.handle("q")
    assert t0 <= robot.of("servoStop")[0][0] <= time.monotonic()  # in the key's own call
    assert_ends_with_stop_then_script(robot)
    fresh(monitor)  # nothing brings it back
    assert not monitor.command(robot.pose, DT)
    assert monitor.check_batch([robot.pose], DT) == (0, "aborted: operator")
    kinds = [r["kind"] for r in read_log(monitor)]
    assert kinds[-3:] == ["abort", "refused", "refused"] and "resume" not in kinds[kinds.index("abort"):]
    assert OperatorKey(monitor, stream=io.StringIO()).start() is False  # not a terminal: not watched


def test_the_operator_key_thread_reads_a_real_terminal(rig):
    robot, _, monitor = rig()
    master, slave = os.openpty()
    try:
        saved = termios.tcgetattr(slave)
        with open(slave, "rb", buffering=0, closefd=False) as tty_in:
            key = OperatorKey(monitor, stream=tty_in)
            assert key.start()
            os.write(master, b"q")
            assert robot.wait_for(lambda: monitor.aborted == "operator")
            key.stop()
        assert termios.tcgetattr(slave) == saved  # the terminal is given back as it was
    finally:
        os.close(master)
        os.close(slave)
    assert_ends_with_stop_then_script(robot)


def test_protective_stops_pause_and_too_many_abort(rig):
    robot, backend, monitor = rig()  # at most 3 within 60 s
    fresh(monitor)
    for n in range(1, 5):
        assert monitor.command(robot.pose + [0, 0.005, 0, 0, 0, 0], DT)
        stops_before = len(robot.of("servoStop"))
        robot.protective = True
        assert robot.wait_for(lambda: backend.protective_stops == n)
        assert robot.wait_for(lambda: len(robot.of("servoStop")) > stops_before)
        if n == 4:
            break
        assert not monitor.command(robot.pose, DT)
        assert read_log(monitor)[-1]["reason"] == f"paused: protective stop ({n} within 60 s)"
        robot.protective = False
        assert robot.wait_for(lambda: not backend.protective_stopped())
        fresh(monitor)  # cleared on the pendant and the markers fresh: go on
        assert robot.names().count("reuploadScript") == n
    with pytest.raises(BridgeAbort, match="bridge aborted: 4 protective stops within 60 s"):
        monitor.tick(time.monotonic())
    assert_ends_with_stop_then_script(robot)
    with pytest.raises(BridgeAbort):
        monitor.command(robot.pose, DT)
    kinds = [r["kind"] for r in read_log(monitor)]
    assert kinds.count("protective_stop") == 3 and "abort" in kinds and kinds[-1] == "refused"


def test_an_emergency_stop_aborts(rig):
    robot, backend, monitor = rig()
    fresh(monitor)
    assert monitor.command(steps((0.01, 0, 0))[0], DT)
    robot.emergency = True
    assert robot.wait_for(lambda: "stopScript" in robot.names())
    assert_ends_with_stop_then_script(robot)
    with pytest.raises(BridgeAbort, match="bridge aborted: emergency stop"):
        monitor.tick(time.monotonic())


def test_the_mirrors_base_shift_moves_the_reached_poses_too():
    # The mirror asks the scene-frame constraint about base-frame poses; the poses the arm
    # will reach are shifted with them (bridge.mirror.BaseShiftedConstraint).
    from actors.demonstrator import R_DOWN
    from bridge.mirror import BaseShiftedConstraint
    from cbl_core.ur5_collision import Box
    from cbl_core.ur5_model import PADDLE_RADIUS, PUSHER_LENGTH

    table = Box("table", (0.0, 0.0, -0.05), (2.0, 2.0, 0.05))
    over = np.concatenate([[0.4, 0.1, PUSHER_LENGTH + PADDLE_RADIUS + 0.006], kin.matrix_to_axis_angle(R_DOWN)])
    shifted = BaseShiftedConstraint(PoseConstraint(over[None], 0.04, obstacles=[table]), base=(0, 0, 0.01))
    lowered = over - np.array([0, 0, 0.01, 0, 0, 0])  # in the base frame: `over` in the scene's
    assert shifted.passes(lowered[None])[0] and shifted(lowered[None])
    inside = lowered - np.array([0, 0, 0.008, 0, 0, 0])  # 2 mm into the table once shifted
    assert not shifted.passes(lowered[None], inside[None])[0]
    assert shifted.passes(inside[None], lowered[None])[0]
