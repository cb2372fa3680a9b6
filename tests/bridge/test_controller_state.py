"""What the bridge makes of the controller's state (bridge.controller_state), its checks at
connect (bridge.connect_checks) and the session's pacing (bridge.session.Pacer): pure
functions, no robot."""
import numpy as np
import pytest

from bridge import connect_checks as checks
from bridge.controller_state import ControllerState, OutputAge, assess
from bridge.session import Pacer
from cbl_core import ur5_kinematics as kin
from cbl_core.errors import CBLError

PERIOD = 0.008
NORMAL, PROGRAM = 1 << 0, (1 << 0) | (1 << 1)  # safety bit0: normal mode; robot bits: power on, program running


def state(runtime=2, safety=NORMAL, robot=PROGRAM, stale=0.0):
    return ControllerState(runtime_state=runtime, safety_bits=safety, robot_bits=robot, timestamp=1.0, stale_s=stale)


@pytest.mark.parametrize("kw, kind, code", [
    ({}, "move", None),
    ({"stale": 2.5 * PERIOD}, "hold", "stale"),
    ({"stale": 1.5 * PERIOD}, "move", None),
    ({"safety": NORMAL | 1 << 2}, "hold", "protective"),
    ({"safety": 1 << 4}, "hold", "safeguard"),
    ({"safety": NORMAL | 1 << 1}, "hold", "reduced"),
    ({"safety": NORMAL | 1 << 3}, "hold", "recovery"),
    ({"safety": 0}, "hold", "not_normal"),
    ({"safety": 1 << 6 | 1 << 7}, "abort", "estop"),
    ({"safety": NORMAL | 1 << 9}, "abort", "fault"),
    ({"safety": NORMAL | 1 << 8}, "abort", "fault"),
    ({"runtime": 4}, "hold", "not_playing"),          # paused
    ({"runtime": 1, "robot": 1}, "hold", "not_playing"),  # stopped
    ({"robot": 1}, "hold", "not_playing"),            # playing, but the program bit is off
])
def test_every_state_has_a_verdict_and_only_normal_playing_fresh_moves(kw, kind, code):
    v = assess(state(**kw), PERIOD)
    assert (v.kind, v.code) == (kind, code)
    assert (v.reason is None) == (kind == "move")


def test_an_emergency_stop_outranks_everything_else():
    v = assess(state(runtime=1, safety=1 << 7 | 1 << 2, stale=1.0), PERIOD)
    assert v.kind == "abort" and "emergency stop" in v.reason


def test_connect_checks_each_refuse_in_one_line():
    assert checks.parse_version("URSoftware 5.11.0.108249 (Feb 21 2023)") == (5, 11, 0)
    assert checks.controller_series((3, 15, 8)) == "CB-series"
    checks.check_frequency(125.0, (3, 15, 8))
    checks.check_frequency(500.0, (5, 11, 0))
    q = np.array([0.3, -1.6, 1.9, -1.9, -1.57, 0.2])
    checks.check_kinematics(q, kin.fk(q))
    checks.check_tcp_offset([0, 0, 0, 0, 0, 0])
    checks.check_modes(7, 1)
    for call, words in [
        (lambda: checks.parse_version("could not understand: 'PolyscopeVersion'"), "not a version"),
        (lambda: checks.check_frequency(500.0, (3, 15, 8)), "125 Hz at most"),
        (lambda: checks.check_frequency(1000.0, (5, 11, 0)), "500 Hz at most"),
        (lambda: checks.check_modes(5, 1), "not running"),
        (lambda: checks.check_modes(7, 3), "safety mode is 3"),
        (lambda: checks.check_tcp_offset([0, 0, 0.15, 0, 0, 0]), "not zero"),
        (lambda: checks.check_tcp_offset([0, 0, 0]), "not 6 numbers"),
        (lambda: checks.check_kinematics(q, kin.fk(q) + [0, 0, 0.003, 0, 0, 0]), "3.0 mm"),
        (lambda: checks.check_kinematics(q, [np.nan] * 6), "6 finite numbers"),
    ]:
        with pytest.raises(CBLError) as e:
            call()
        assert words in str(e.value) and "\n" not in str(e.value)


def test_a_ur5e_reading_fails_the_ur5_kinematics_check():
    from cbl.ursim.kinematics import MODELS, Arm

    q = np.array([0.3, -1.6, 1.9, -1.9, -1.57, 0.2])
    with pytest.raises(CBLError, match="a UR5e"):
        checks.check_kinematics(q, Arm(MODELS["ur5e"]).fk(q))


def test_the_pacer_keeps_deadlines_and_never_bursts_after_an_overrun():
    now, slept = [0.0], []

    def sleep(s):
        slept.append(s)
        now[0] += s
    p = Pacer(0.05, clock=lambda: now[0], sleep=sleep)
    p.wait()
    now[0] += 0.02  # a step's own work
    p.wait()
    assert slept == pytest.approx([0.05, 0.03])
    now[0] += 0.2  # a step four periods long
    p.wait()
    assert p.overruns == 1 and slept[-1] == pytest.approx(0.03)  # no sleep for the late step
    p.wait()
    assert slept[-1] == pytest.approx(0.05)  # then whole periods again, not a burst of short ones


def test_output_age_counts_from_the_fastest_delivery_not_from_the_loops_phase():
    P = 0.008
    age = OutputAge()
    # Packages every period, each seen by a loop that reads 0.5 ms before the next arrives:
    # seen up to a period after it came, which is not silence.
    assert age.update(100.0 + 0.0030, 0.0) == 0.0
    ages = [age.update(100.0 + k * P + 0.0075, k * P) for k in range(1, 50)]
    assert max(ages) <= 0.0046
    # One package a period late, in the worst phase: still under two periods.
    assert age.update(100.0 + 50 * P + 0.0079, 49 * P) < 2 * P
    # Output stops: the age grows with the bridge's clock, past two periods in 2.5.
    assert age.update(100.0 + 52.5 * P, 49 * P) > 2 * P
    # A clock that drifts 50 ppm from the bridge's is followed, not read as ever older.
    drift = [age.update(200.0 + k * P * (1 + 5e-5), 1000.0 + k * P) for k in range(20000)]
    assert max(drift[100:]) < P
    # The controller restarted its clock: start over.
    assert age.update(500.0, 0.5) == 0.0 and age.update(500.008, 0.508) < 1e-9
