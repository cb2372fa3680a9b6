"""The checks the RTDE backend makes once, at connect, before the first motion: each failure
is one line that says what is wrong on the robot and how to fix it.

- the controller's series and the servo frequency: RTDE serves at most 125 Hz on a
  CB-series controller and 500 Hz on an e-Series one;
- robot and safety modes normal (powered, brakes released, no stop);
- the TCP offset on the pendant zero: the bridge commands tool0 (the flange) poses;
- the controller's kinematics those of the UR5 the bridge models: fk(getActualQ()) must
  put tool0 where getActualTCPPose() says, within 2 mm. A UR5e (d1 = 0.1625 m against the
  UR5's 0.0892 m), a UR10 or a wrong model fails this by centimetres.
"""
from __future__ import annotations

import re

import numpy as np

from cbl_core import ur5_kinematics as kin
from cbl_core.errors import CBLError

from .controller_state import ROBOT_MODE_RUNNING, SAFETY_MODE_NORMAL

FREQUENCY_MAX_CB = 125.0       # Hz, RTDE on a CB-series (CB3) controller
FREQUENCY_MAX_E = 500.0        # Hz, RTDE on an e-Series controller
TCP_OFFSET_TOLERANCE = 1e-4    # m and rad: a zero offset as the pendant stores it
KINEMATICS_TOLERANCE = 0.002   # m: fk(actual q) against the actual TCP pose
ROTATION_TOLERANCE = 0.0175    # rad (1 degree), the same comparison's orientation


def parse_version(text: str) -> tuple:
    """(major, minor, bugfix) from PolyscopeVersion's answer, e.g. 'URSoftware 5.11.0.108249 (Feb 21 2023)'."""
    m = re.search(r"(\d+)\.(\d+)\.(\d+)", str(text))
    if not m:
        raise CBLError(f"the controller's PolyscopeVersion answer is not a version: {str(text)[:80]!r}")
    return tuple(int(x) for x in m.groups())


def controller_series(version: tuple) -> str:
    return "CB-series" if version[0] < 5 else "e-Series"


def check_frequency(frequency: float, version: tuple) -> None:
    series = controller_series(version)
    most = FREQUENCY_MAX_CB if series == "CB-series" else FREQUENCY_MAX_E
    if frequency > most:
        raise CBLError(f"RTDE frequency {frequency:g} Hz is more than a {series} controller serves "
                       f"({most:g} Hz at most, version {'.'.join(map(str, version))})")


def check_modes(robot_mode: int, safety_mode: int) -> None:
    if int(robot_mode) != ROBOT_MODE_RUNNING:
        raise CBLError(f"the robot is not running (robot mode {int(robot_mode)}, want {ROBOT_MODE_RUNNING}): "
                       "power it on and release the brakes on the pendant")
    if int(safety_mode) != SAFETY_MODE_NORMAL:
        raise CBLError(f"the robot's safety mode is {int(safety_mode)}, not normal ({SAFETY_MODE_NORMAL}): "
                       "clear the stop on the pendant first")


def check_tcp_offset(offset) -> None:
    off = np.asarray(offset, float).reshape(-1)
    if off.shape != (6,) or not np.all(np.isfinite(off)):
        raise CBLError(f"getTCPOffset gave {list(np.ravel(offset))}, not 6 numbers")
    if np.max(np.abs(off)) > TCP_OFFSET_TOLERANCE:
        raise CBLError(f"the pendant's TCP offset is {np.round(off, 4).tolist()}, not zero: the bridge "
                       "commands tool0 poses; set the TCP to zero (Installation > General > TCP)")


def check_kinematics(q, tcp_pose) -> None:
    q, pose = np.asarray(q, float).reshape(-1), np.asarray(tcp_pose, float).reshape(-1)
    if q.shape != (6,) or pose.shape != (6,) or not (np.all(np.isfinite(q)) and np.all(np.isfinite(pose))):
        raise CBLError("the controller's joints or TCP pose are not 6 finite numbers")
    dpos, drot = (float(np.ravel(x)[0]) for x in kin.pose_distance(kin.fk(q)[None], pose[None]))
    if dpos > KINEMATICS_TOLERANCE or drot > ROTATION_TOLERANCE:
        raise CBLError(f"the controller's TCP pose is {1000 * dpos:.1f} mm and {np.degrees(drot):.2f} deg from "
                       f"where the UR5's kinematics put its joints (at most {1000 * KINEMATICS_TOLERANCE:g} mm): "
                       "this is not a UR5 (a UR5e?), or its TCP offset is not zero")
