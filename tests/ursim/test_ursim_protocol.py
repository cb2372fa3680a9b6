"""cbl ursim: the pure controller (fast, no sockets), then the genuine ur-rtde 1.6.5 client
against the emulator, each test on its own loopback address.

The emulator runs in a child process (`python -m cbl.ursim.cli`): ur-rtde's pybind11 calls
hold the GIL while they block, so an emulator in the test's own process would starve.
"""
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cbl.ursim import controller as C
from cbl.ursim.control_script import ControlScript
from cbl.ursim.kinematics import MODELS, Arm, dh_fk
from cbl.ursim.plant import KinematicPlant
from cbl_core import ur5_kinematics as K
from ursim_proc import dash

ROOT = Path(__file__).resolve().parents[2]
Q0 = np.array([0.0, -1.57, 1.57, -1.57, -1.57, 0.0])
SCRIPT = 'def rtde_control():\n    textmsg("RTDE Control Script Loaded (x)")\n    x = read_input_integer_reg(0)\nend\n'


# ----------------------------------------------------------------------------- pure controller
def _ctrl(model="ur5", **kw):
    return C.URController(KinematicPlant(Q0), model=model, **kw)


def test_generic_fk_matches_cbl_core_ur5_and_ur5e_ik_round_trips():
    rng = np.random.default_rng(0)
    qs = rng.uniform(-np.pi, np.pi, (20, 6))
    m = MODELS["ur5"]
    np.testing.assert_allclose(dh_fk(qs, m.d, m.a), K.fk_matrix(qs), atol=1e-12)
    arm = Arm(MODELS["ur5e"], (0, 0, 0.15, 0, 0, 0))
    pose = arm.fk(Q0 + 0.05)
    q = arm.ik(pose, Q0)
    assert q is not None and np.allclose(arm.fk(q), pose, atol=1e-6)
    # the UR5e is not the UR5: the same joints put the flange elsewhere
    assert np.linalg.norm(Arm(MODELS["ur5e"]).fk(Q0)[:3] - Arm(MODELS["ur5"]).fk(Q0)[:3]) > 0.02


def test_servo_lag_is_first_order_about_the_lookahead():
    c = _ctrl()
    c.start_program(None)
    goal = Q0 + np.array([0.1, 0, 0, 0, 0, 0])
    t63 = None
    for i in range(200):
        c.servo_j(goal, lookahead=0.1, gain=300)
        c.step()
        frac = (c.plant.joints()[0] - Q0[0]) / 0.1
        if t63 is None and frac >= 1 - np.exp(-1):
            t63 = (i + 1) * c.dt
    assert t63 is not None and 0.08 <= t63 <= 0.13  # tau = lookahead (+ 1/gain, + one period)
    assert abs(c.plant.joints()[0] - goal[0]) < 1e-4  # held target: converges
    c2 = _ctrl()
    for _ in range(3):
        c2.servo_j(Q0 + 1.0, lookahead=0.03, gain=2000)
        c2.step()
    # a 1 rad jump is clipped to the joint speed limit per period
    assert np.max(np.abs(c2.plant.joints() - Q0)) <= 3 * 3.14 * c2.dt + 1e-9


def test_watchdog_pause_and_protective_stop_without_sockets():
    c = _ctrl()
    c.start_program(ControlScript(SCRIPT, c))
    c.step()
    assert c.out_int[0] == 1 and c.robot_status_bits() == 3  # ready; power on + program running
    c.set_watchdog("input_int_register_0", 10.0)  # 0.1 s
    for _ in range(12):  # 96 ms: kicked by nobody, still inside the period
        c.step()
    assert c.program_running
    for _ in range(2):
        c.step()
    assert not c.program_running and c.stats["watchdog_expiries"] == 1
    c.start_program(ControlScript(SCRIPT, c))
    c.step()
    assert c.pause("test") and c.runtime_state == C.PAUSING
    c.step()
    assert c.runtime_state == C.PAUSED and c.robot_status_bits() & 2 == 0
    assert c.play()
    c.step()
    assert c.runtime_state == C.PLAYING

    class Touching(KinematicPlant):
        contact = False

        def arm_contact(self):
            return self.contact
    p = Touching(Q0)
    c = C.URController(p)
    c.start_program(ControlScript(SCRIPT, c))
    c.servo_j(Q0 + 0.2)
    for _ in range(5):
        c.step()
    p.contact = True
    c.step()
    assert c.safety_mode == C.PROTECTIVE_STOP and c.safety_status_bits() & 4
    assert not c.program_running and np.allclose(c.q_target, p.joints())
    c.start_program(ControlScript(SCRIPT, c))  # refused while protectively stopped
    assert not c.program_running
    p.contact = False
    assert c.unlock_protective_stop() and c.safety_mode == C.NORMAL


def test_control_script_register_protocol_in_process():
    c = _ctrl(tcp_offset=[0, 0, 0.15, 0, 0, 0])
    s = ControlScript(SCRIPT, c)
    c.start_program(s)
    c.step()
    c.write_inputs({"input_int_register_0": 40})  # getTCPOffset
    c.step()
    assert c.out_int[0] == 2 and np.allclose(c.out_double[:6], [0, 0, 0.15, 0, 0, 0])
    c.step()
    assert c.out_int[0] == 2  # done is held until the client clears the command
    c.write_inputs({"input_int_register_0": 0})
    c.step()
    assert c.out_int[0] == 1
    c.write_inputs({"input_int_register_0": 77})  # not emulated: answered, counted
    c.step()
    assert c.out_int[0] == 2 and s.unknown[77] == 1
    c.write_inputs({"input_int_register_0": 255})  # not taken before the client clears 77
    c.step()
    assert c.program_running
    c.write_inputs({"input_int_register_0": 0})
    c.step()
    c.write_inputs({"input_int_register_0": 255})
    c.step()
    assert c.runtime_state == C.STOPPED and c.robot_status_bits() & 2 == 0


def test_reset_scene_resyncs_targets():
    class Scene(KinematicPlant):
        def reset_scene(self, seed):
            self._q = Q0 + 0.1 * seed
            return {"seed": seed}
    c = C.URController(Scene(Q0))
    assert c.reset_scene(2) == {"seed": 2}
    np.testing.assert_allclose(c.q_target, Q0 + 0.2)
    c.step()
    np.testing.assert_allclose(c.plant.joints(), Q0 + 0.2)  # no motion back to the old target


# ----------------------------------------------------------------------------- the genuine client
_next = [2 + (os.getpid() % 40) * 6]


def _host():
    _next[0] += 1
    return f"127.0.0.{_next[0] % 250 + 2}"


class Sim:
    def __init__(self, *args):
        self.host = _host()
        self.proc = subprocess.Popen([sys.executable, "-u", "-m", "cbl.ursim.cli", "--host", self.host, "--json", *args],
                                     cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     env=dict(os.environ, OMP_NUM_THREADS="1"))
        line = self.proc.stdout.readline()
        assert line, self.proc.stderr.read()
        self.ready = json.loads(line)

    def dash(self, *cmds):
        return dash(self.host, *cmds)

    def close(self):
        self.proc.terminate()
        out, self.stderr = self.proc.communicate(timeout=5)
        return json.loads(out.strip().splitlines()[-1])


@pytest.fixture
def sim(request):
    s = Sim(*getattr(request, "param", ()))
    yield s
    s.close()


@pytest.fixture
def ur(sim):
    import rtde_control
    import rtde_receive
    r = rtde_receive.RTDEReceiveInterface(sim.host)
    c = rtde_control.RTDEControlInterface(sim.host)
    yield sim, r, c
    c.disconnect()
    r.disconnect()


def _wait(pred, timeout=1.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.002)
    return pred()


def test_state_through_the_receive_interface(ur):
    sim, r, c = ur
    np.testing.assert_allclose(r.getActualQ(), Q0, atol=1e-9)
    np.testing.assert_allclose(r.getActualTCPPose(), K.fk(Q0), atol=1e-9)
    t0 = r.getTimestamp()
    assert _wait(lambda: r.getTimestamp() > t0 + 0.05)
    assert r.getRuntimeState() == C.PLAYING and c.isProgramRunning()
    assert r.getSafetyStatusBits() == 1 and r.getRobotStatus() == 3
    assert r.getRobotMode() == 7 and r.getSafetyMode() == 1
    assert c.getTCPOffset() == [0.0] * 6
    assert c.isPoseWithinSafetyLimits(r.getActualTCPPose()) and not c.isPoseWithinSafetyLimits([3, 0, 0, 0, 0, 0])
    assert sim.dash("PolyscopeVersion", "get serial number", "is in remote control", "robotmode", "safetymode",
                    "programState", "running", "foo") == [
        "URSoftware 3.15.8.106339 (Nov 15 2022)", "2019301234", "true", "Robotmode: RUNNING",
        "Safetymode: NORMAL", "PLAYING rtde_control", "Program running: true", "could not understand: 'foo'"]


def test_servol_lag_pause_and_servostop(ur):
    sim, r, c = ur
    p0 = np.array(r.getActualTCPPose())
    v, lags = 0.05, []  # m/s along x, for 2 s at 125 Hz
    start = time.monotonic()  # the ramp in wall-clock time: a late cycle on a busy host moves it on as far
    for i in range(250):
        t = c.initPeriod()
        cmd = p0 + [v * min(time.monotonic() - start, 1.6), 0, 0, 0, 0, 0]
        assert c.servoL(list(cmd), 0.5, 0.5, 0.008, 0.1, 300)
        if 0.4 <= time.monotonic() - start < 1.6:  # steady ramp: the distance behind the command, in time
            lags.append((cmd[0] - r.getActualTCPPose()[0]) / v)
        c.waitPeriod(t)
    lag = float(np.median(lags))
    print(f"servoL lag at 125 Hz, lookahead 0.1 s, gain 300: {1000 * lag:.1f} ms")
    assert 0.09 <= lag <= 0.14  # lookahead + 1/gain + the packages' transport, each a period
    # target leads the actual by a period at most (a kinematic plant): measure from the target
    assert np.linalg.norm(np.array(r.getTargetTCPPose()[:3]) - r.getActualTCPPose()[:3]) < 0.002
    assert _wait(lambda: abs(r.getActualTCPPose()[0] - cmd[0]) < 1e-4)  # converges on the held target
    assert sim.dash("pause") == "Pausing program"
    assert _wait(lambda: r.getRuntimeState() == C.PAUSED)
    assert not c.servoL(list(cmd), 0.5, 0.5, 0.008, 0.1, 300)
    assert sim.dash("play") == "Starting program"
    # The control interface reads its own RTDE connection: it may see the play a package later.
    assert _wait(lambda: r.getRuntimeState() == C.PLAYING and c.isProgramRunning())
    assert c.servoL(list(cmd), 0.5, 0.5, 0.008, 0.1, 300)
    assert c.servoStop(4.0) is True
    c.stopScript()
    assert _wait(lambda: r.getRuntimeState() == C.STOPPED and not c.isProgramRunning())
    stats = json.loads(sim.dash("ursim stats"))
    assert stats["servo_commands"] == 251 and stats["max_tcp_step_mm"] < 1.0
    print("stats", stats)  # 250 + 1 after play; the one while paused never left the client


def test_protective_stop_unlock_and_reupload(ur):
    sim, r, c = ur
    pose = r.getActualTCPPose()
    assert c.servoL(pose, 0.5, 0.5, 0.008, 0.1, 300)
    assert sim.dash("ursim protective-stop") == "protective stop"
    assert _wait(lambda: r.isProtectiveStopped())
    assert r.getSafetyMode() == 3 and r.getSafetyStatusBits() & 4
    # The control interface reads its own RTDE connection: it may see the stop a package later.
    assert _wait(lambda: not c.isProgramRunning())
    assert not c.servoL(pose, 0.5, 0.5, 0.008, 0.1, 300)
    assert sim.dash("safetystatus") == "Safetystatus: PROTECTIVE_STOP"
    assert sim.dash("unlock protective stop") == "Protective stop releasing"
    assert _wait(lambda: not r.isProtectiveStopped())
    assert c.reuploadScript()
    assert _wait(lambda: c.isProgramRunning())
    assert c.servoL(pose, 0.5, 0.5, 0.008, 0.1, 300)


def test_watchdog_stops_the_program(ur):
    sim, r, c = ur
    assert c.setWatchdog(25.0)  # 40 ms
    assert c.kickWatchdog()
    t_kick = r.getTimestamp()
    assert _wait(lambda: r.getRuntimeState() == C.STOPPED, 1.0)
    t_stop = r.getTimestamp()
    # expiry is seen after 1/f, the stopped state one period later (+ the package in flight)
    print(f"watchdog: stopped {1000 * (t_stop - t_kick):.0f} ms after the last kick (period 40 ms)")
    assert 0.04 <= t_stop - t_kick <= 0.1  # 1/f, a period, the packages in flight, this host's stalls
    assert json.loads(sim.dash("ursim stats"))["watchdog_expiries"] == 1


def test_freeze_rtde_stops_the_timestamp(ur):
    sim, r, c = ur
    sim.dash("ursim freeze-rtde 0.5")
    time.sleep(0.05)
    t_frozen = r.getTimestamp()
    time.sleep(0.3)
    assert r.getTimestamp() == t_frozen
    assert _wait(lambda: r.getTimestamp() > t_frozen + 0.3, 1.0)  # the controller's clock ran on


def test_movel_and_teach_mode(ur):
    sim, r, c = ur
    goal = list(np.array(r.getActualTCPPose()) + [0.0, 0.03, -0.02, 0, 0, 0])
    t = time.monotonic()
    assert c.moveL(goal, 0.25, 1.2)
    assert time.monotonic() - t > 0.1  # blocking: the move took its time
    np.testing.assert_allclose(r.getActualTCPPose(), goal, atol=1e-5)
    assert c.teachMode() and c.endTeachMode()
    np.testing.assert_allclose(r.getActualTCPPose(), goal, atol=1e-5)  # no hand: it stays


@pytest.mark.parametrize("sim", [("--model", "ur5e", "--tcp-offset", "0,0,0.15,0,0,0")], indirect=True)
def test_ur5e_500hz_own_kinematics_and_tcp_offset(ur):
    sim, r, c = ur
    assert sim.ready["frequency"] == 500.0
    ts = []
    for _ in range(40):
        ts.append(r.getTimestamp())
        time.sleep(0.001)
    steps = np.diff(sorted(set(ts)))
    assert len(steps) and np.min(steps) < 0.0045  # 2 ms packages, not the CB-series' 8 ms
    np.testing.assert_allclose(c.getTCPOffset(), [0, 0, 0.15, 0, 0, 0], atol=1e-12)
    expected = Arm(MODELS["ur5e"], (0, 0, 0.15, 0, 0, 0)).fk(Q0)
    np.testing.assert_allclose(r.getActualTCPPose(), expected, atol=1e-9)
    assert sim.dash("PolyscopeVersion").startswith("URSoftware 5.11")
    pose = r.getActualTCPPose()
    assert c.servoL(list(np.array(pose) + [0.01, 0, 0, 0, 0, 0]), 0.5, 0.5, 0.002, 0.1, 300)
    assert _wait(lambda: abs(r.getActualTCPPose()[0] - pose[0] - 0.01) < 1e-4, 2.0)


def test_cli_errors_and_help():
    bad = subprocess.run([sys.executable, "-m", "cbl.ursim.cli", "--tcp-offset", "1,2"], cwd=ROOT,
                         capture_output=True, text=True, timeout=30)
    assert bad.returncode == 2 and "expected 6 comma-separated numbers" in bad.stderr
    helptext = subprocess.run([sys.executable, "-m", "cbl.ursim.cli", "--help"], cwd=ROOT,
                              capture_output=True, text=True, timeout=30).stdout
    for word in ("30004", "29999", "30003", "ur5e", "ursim protective-stop", "ursim freeze-rtde", "ursim estop"):
        assert word in helptext
