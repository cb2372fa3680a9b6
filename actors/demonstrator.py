"""The scripted demonstrator: solves each CBL task from privileged state.

It reads the initial condition straight from the simulator (cube and goal, or the
cabinet's pose), lays TCP waypoints for the task, interpolates them (linear in position,
geodesic in orientation), converts each TCP pose into a tool0 pose, and tracks the result
through the closed-form IK (the solution nearest the current configuration) with
joint-position actions. These demonstrations seed the skill model (the paper's D_s).

Each segment takes a fixed number of control steps whatever the IC (`steps` below), so
all demonstrations of a task are time-aligned: the descent, the contact and the lift
happen at the same phase. The skill model regresses over phase, so aligned demonstrations
make its mean trajectory a proper average demonstration rather than a blur of corners
taken at different times.

Waypoints (TCP, UR base frame):
- cube push: above and behind the cube -> down to cube height -> push along +x until the
  cube sits on the goal -> lift. The difficult task rolls the tool by DIFFICULT_TILT about
  the push direction, away from the wall, so the wrist clears it.
- shelf push: the push frame turned by the IC's direction; the tool leans SHELF_PITCH
  forward (tip ahead of the flange, so the tip goes under the board while the wrist stays
  in front of it); above and behind the cube -> down -> push to the goal -> back out along
  the push (a lift under the board would strike it) -> lift.
- drawer: above the gap between handle bar and drawer front -> down into it -> pull along
  the drawer's axis by PULL_DISTANCE -> lift.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cbl_core import ur5_kinematics as kin
from cbl_core.ur5_model import PADDLE_HALF_WIDTH, PADDLE_RADIUS, TCP_OFFSET

from .tasks import cube_push_simple as push
from .tasks import drawer_pull as drawer
from .tasks import cube_push_shelf as shelf
from .tasks.cube_push_difficult import CubePushDifficultEnv
from .tasks.drawer_pull import DrawerPullEnv

CONTROL_DT = 0.05  # s, the tasks' 20 Hz control
SETTLE_STEPS = 6  # control steps held at the end so the scene comes to rest
DIFFICULT_TILT = np.deg2rad(35.0)
PULL_DISTANCE = 0.20
SHELF_PITCH = np.deg2rad(40.0)
# Tool pointing straight down (tool z = -world z), tool x along world +x.
R_DOWN = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


@dataclass
class Waypoint:
    tcp: np.ndarray  # (3,) TCP position
    rot: np.ndarray  # (3, 3) tool orientation
    steps: int  # control steps on the way to this waypoint


def tcp_to_tool0(tcp: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """tool0 pose [x, y, z, rx, ry, rz] that puts the TCP at `tcp` with orientation `rot`."""
    flange = tcp - rot @ TCP_OFFSET
    return np.concatenate([flange, kin.matrix_to_axis_angle(rot)])


def interpolate(start: Waypoint, waypoints: list[Waypoint]) -> np.ndarray:
    """tool0 poses (T, 6), one per control step, through the waypoints."""
    poses = []
    prev = start
    for wp in waypoints:
        r_rel = prev.rot.T @ wp.rot
        n = wp.steps
        axis_angle = kin.matrix_to_axis_angle(r_rel)
        for i in range(1, n + 1):
            s = i / n
            rot = prev.rot @ kin.axis_angle_to_matrix(axis_angle * s)
            poses.append(tcp_to_tool0(prev.tcp + (wp.tcp - prev.tcp) * s, rot))
        prev = wp
    poses.extend([poses[-1]] * SETTLE_STEPS)
    return np.asarray(poses)


def plan_cube_push(env) -> list[Waypoint]:
    cube = env.cube.pose.p[0].cpu().numpy().astype(float)
    goal = env.goal_region.pose.p[0].cpu().numpy().astype(float)
    tilt = DIFFICULT_TILT if isinstance(env, CubePushDifficultEnv) else 0.0
    # Roll about world x by -tilt: the tip stays at the cube, the flange leans to +y.
    rot = rot_x(-tilt) @ R_DOWN
    h = push.CUBE_HALF
    r = PADDLE_RADIUS  # the paddle's face is what meets the cube
    standoff = h + r + 0.012  # cube half, paddle radius, clearance
    contact = h + r - 0.002
    # Low enough to meet the cube's face, high enough that the paddle's lower end (it
    # dips when the tool rolls) clears the table by 8 mm, room for the skill model's
    # smoothing of the descent.
    z_push = PADDLE_RADIUS + PADDLE_HALF_WIDTH * np.sin(tilt) + 0.008
    return [
        Waypoint(np.array([cube[0] - standoff, cube[1], 0.14]), rot, 30),
        Waypoint(np.array([cube[0] - standoff, cube[1], z_push]), rot, 16),
        Waypoint(np.array([goal[0] - contact, goal[1], z_push]), rot, 40),
        Waypoint(np.array([goal[0] - standoff - 0.02, goal[1], z_push + 0.01]), rot, 6),
        Waypoint(np.array([goal[0] - standoff - 0.02, goal[1], 0.14]), rot, 10),
    ]


def plan_shelf_push(env) -> list[Waypoint]:
    start, goal = env.push_plan()
    d = goal - start
    yaw = float(np.arctan2(d[1], d[0]))
    u = np.array([np.cos(yaw), np.sin(yaw), 0.0])  # the push direction
    # Leaning forward by the pitch about the push frame's y: the tool's z (flange to tip)
    # gains a component along the push.
    rot = rot_z(yaw) @ rot_y(-SHELF_PITCH) @ R_DOWN
    h, r = shelf.CUBE_HALF, PADDLE_RADIUS
    standoff, contact = h + r + 0.012, h + r - 0.002
    # 14 mm over the table (the paper's pushes keep 8 mm): GMR smooths the descent into the
    # push by a few millimetres, and the refinement's first exploration moves the height
    # by about as much; at 8 mm the GMM's paddle passed 5 mm over the table and a third of
    # the initial policy's training episodes struck it.
    z_push = PADDLE_RADIUS + 0.011
    s3, g3 = np.array([*start, 0.0]), np.array([*goal, 0.0])
    z = np.array([0.0, 0.0, 1.0])
    return [
        Waypoint(s3 - standoff * u + 0.14 * z, rot, 30),
        Waypoint(s3 - standoff * u + z_push * z, rot, 16),
        Waypoint(g3 - contact * u + z_push * z, rot, 60),
    ]


def plan_drawer_pull(env) -> list[Waypoint]:
    origin, yaw = env.cabinet_frame()
    origin = origin[0].cpu().numpy().astype(float)
    yaw = float(yaw[0])
    r_cab = rot_z(yaw)
    rot = r_cab @ R_DOWN

    def cab(x, y, z):
        return origin + r_cab @ np.array([x, y, z])

    # Middle of the slot between the bar's back face and the drawer front.
    bar_back = -drawer.HANDLE_STANDOFF + drawer.HANDLE_HALF[0]
    x_slot = bar_back / 2
    z_hook = drawer.DRAWER_CENTRE_Z - 0.035
    z_above = drawer.BODY_HEIGHT + 0.08
    return [
        Waypoint(cab(x_slot, 0, z_above), rot, 30),
        Waypoint(cab(x_slot, 0, z_hook), rot, 20),
        Waypoint(cab(x_slot - PULL_DISTANCE, 0, z_hook), rot, 50),
        Waypoint(cab(x_slot - PULL_DISTANCE, 0, z_above), rot, 20),
    ]


def plan(env) -> np.ndarray:
    """tool0 pose trajectory (T, 6) for the env's current initial condition."""
    env = env.unwrapped
    q = env.agent.robot.get_qpos()[0].cpu().numpy().astype(float)
    start_t = kin.fk_matrix(q)
    start = Waypoint(start_t[:3, :3] @ TCP_OFFSET + start_t[:3, 3], start_t[:3, :3], 0)
    if isinstance(env, DrawerPullEnv):
        waypoints = plan_drawer_pull(env)
    elif isinstance(env, shelf.CubePushShelfEnv):
        waypoints = plan_shelf_push(env)
    else:
        waypoints = plan_cube_push(env)
    return interpolate(start, waypoints)


def joint_targets(env, tool0_poses: np.ndarray) -> tuple[np.ndarray, bool]:
    """Nearest-IK joint targets along the pose trajectory; False if a pose is unreachable."""
    q = env.unwrapped.agent.robot.get_qpos()[0].cpu().numpy().astype(float)
    out = []
    for pose in tool0_poses:
        q_next, ok = kin.nearest_ik(pose, q)
        if not bool(ok):
            return np.asarray(out), False
        out.append(q_next)
        q = q_next
    return np.asarray(out), True


def run_episode(env, seed: int) -> dict:
    """Reset with `seed` (and the task's `demonstration_ic`) and execute one demonstration
    (env in `pd_joint_pos` mode)."""
    fixed = dict(env.unwrapped.demonstration_ic)
    env.reset(seed=seed, options={"initial_condition": fixed} if fixed else None)
    targets, reachable = joint_targets(env, plan(env))
    info = {}
    for q in targets:
        _, _, _, _, info = env.step(q.astype(np.float32))
        if bool(info["collision"]):
            break
    success = reachable and bool(info.get("success", False))
    return {"seed": seed, "success": success, "collision": bool(info.get("collision", False)),
            "reachable": reachable, "steps": len(targets)}
