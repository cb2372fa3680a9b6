"""Each task's HAP task space: the workspace grid, the tool orientations and the static
obstacles, handed to the pure `hap` package. The geometry is imported from the task files,
so it cannot drift.

Workspace boxes bound the tool0 (flange) positions that the demonstrations pass through,
with a margin (see `cbl hap build`). The resolution is 4 cm. The pushes' lowest grid level
is their working height: tool0 runs the push at 0.137 m (the difficult push's rolled tool)
to 0.154 m (upright), within 1.3 cm of the level at 0.15 m. With the levels 3 cm lower
(0.12, 0.16, ...) the grid pose nearest the demonstrated push was the one 2 cm under it,
where a rolled tool meets the table and no IK solution is valid, so the paper's constraint
(the nearest grid pose must be allowed, hap/roadmap.py) refused 37% of the difficult
push's demonstrated poses; at 0.15 m it admits all of them, on both pushes.

Orientations are all the tool pointing down, the demonstrator's R_DOWN, plus:
- pushing: rolls about the push direction (world x) from +50 to -50 degrees in 10 degree
  steps. The difficult task needs about -35 degrees to keep the wrist off the wall.
- drawer: yaws about world z from -0.3 to +0.3 rad in 0.1 rad steps. The cabinet's yaw
  varies by +-0.2 rad.

The shelf push (CBL-CubePushShelf-v0) is the task whose space is as wide as a user would
give a skill near an obstacle: roll -90..90, pitch -45..45 and yaw -90..90 degrees, in 30
degree steps (pitch at +-15 and +-45), on a 6 cm grid. 30 degrees is 6.7 cm in the pose
metric (hap/metric.py), inside the 9 cm neighbour radius, so neighbouring orientations
are joined; at 45 degree steps (10.2 cm) every orientation was an island of its own, and
the roadmap a twentieth of the baseline poses for the metric's sake, not the robot's.
Its obstacles are the table, the shelf's boards, cabinet and back, and the beam over the robot.
The grid reaches from near the base (x 0.14, where the elbow-forward posture
cannot reach) to under the board (x 0.74).

Obstacles are the table and the wall for pushing. The cube is not an obstacle: it is
pushed. The cabinet moves between initial conditions, so the drawer's roadmap treats as
an obstacle only the part of the cabinet body that every initial condition occupies: the
"cabinet core" box below.
"""
from __future__ import annotations

import numpy as np

from cbl_core import ur5_kinematics as kin
from cbl_core.ur5_collision import Box
from hap.pose_set import TaskSpace

from .demonstrator import R_DOWN, rot_x, rot_y, rot_z
from .envs import check_task
from .tasks import common, cube_push_shelf as shelf, cube_push_simple as push, drawer_pull as drawer

RESOLUTION = 0.04
PUSH_ROLLS_DEG = (50, 40, 30, 20, 10, 0, -10, -20, -30, -40, -50)
DRAWER_YAWS = (-0.3, -0.2, -0.1, 0.0, 0.1, 0.2, 0.3)
SHELF_RESOLUTION = 0.06
SHELF_ROLLS_DEG = (-90, -60, -30, 0, 30, 60, 90)
SHELF_PITCHES_DEG = (-45, -15, 15, 45)
SHELF_YAWS_DEG = (-90, -60, -30, 0, 30, 60, 90)
PUSH_LOWEST_LEVEL = 0.15  # m: the pushes' working height of tool0 (module docstring)


def _table() -> Box:
    return Box("table", common.TABLE_CENTRE, common.TABLE_HALF)


def _wall() -> Box:
    return Box("wall", push.WALL_CENTRE, push.WALL_HALF)


def _cabinet_core() -> Box:
    """The box inside the cabinet body for every IC: front at x <= 0.58 + small yaw
    effects, depth 0.30, half width 0.20, shifted by up to 0.10 in y and turned by up to
    0.2 rad (checked at the corners of the IC range in the tests)."""
    x0 = drawer.DrawerPullEnv.cabinet_x_range[1] + 0.12
    x1 = drawer.DrawerPullEnv.cabinet_x_range[0] + drawer.BODY_DEPTH - 0.02
    return Box("cabinet_core", ((x0 + x1) / 2, 0.0, drawer.BODY_HEIGHT / 2),
               ((x1 - x0) / 2, 0.07, drawer.BODY_HEIGHT / 2))


def _shelf_space(task: str) -> TaskSpace:
    rots = [kin.matrix_to_axis_angle(rot_z(np.deg2rad(y)) @ rot_y(np.deg2rad(p)) @ rot_x(np.deg2rad(r)) @ R_DOWN)
            for y in SHELF_YAWS_DEG for p in SHELF_PITCHES_DEG for r in SHELF_ROLLS_DEG]
    obstacles = [_table(), Box("shelf_board", shelf.BOARD_CENTRE, shelf.BOARD_HALF),
                 Box("shelf_upper", shelf.UPPER_CENTRE, shelf.UPPER_HALF),
                 Box("shelf_cabinet", shelf.CABINET_CENTRE, shelf.CABINET_HALF),
                 Box("shelf_back", shelf.BACK_CENTRE, shelf.BACK_HALF), Box("beam", shelf.BEAM_CENTRE, shelf.BEAM_HALF)]
    return TaskSpace(task, (0.14, -0.24, 0.08), (0.74, 0.24, 0.32), SHELF_RESOLUTION,
                     [tuple(r) for r in rots], obstacles,
                     "tool down, roll +-90, pitch +-45, yaw +-90 deg; table, shelf and the beam over the robot")


def task_space(task: str) -> TaskSpace:
    check_task(task)
    if task == "CBL-CubePushShelf-v0":
        return _shelf_space(task)
    if task == "CBL-DrawerPull-v0":
        rots = [kin.matrix_to_axis_angle(rot_z(y) @ R_DOWN) for y in DRAWER_YAWS]
        return TaskSpace(task, (0.24, -0.16, 0.24), (0.60, 0.16, 0.52), RESOLUTION,
                         [tuple(r) for r in rots], [_table(), _cabinet_core()],
                         "tool down, yaw -0.3..0.3 rad; table and cabinet core")
    rots = [kin.matrix_to_axis_angle(rot_x(np.deg2rad(r)) @ R_DOWN) for r in PUSH_ROLLS_DEG]
    return TaskSpace(task, (0.28, -0.04, PUSH_LOWEST_LEVEL), (0.64, 0.20, PUSH_LOWEST_LEVEL + 0.36), RESOLUTION,
                     [tuple(r) for r in rots], [_table(), _wall()],
                     "tool down, roll +50..-50 deg about x; table and wall")
