"""The UR5's primitive geometry and its URDF, generated from the public kinematics.

ManiSkill ships no UR5 and nothing can be downloaded here, so the robot is described in
code: the DH chain of `ur5_kinematics` (ros-industrial `ur_description`, CB-series UR5),
the joint limits, and capsules around each link. The same capsule list feeds the URDF the
simulator loads and, later, any analytic collision model, so the two cannot drift apart.

Frames. `base_link` *is* the UR controller's base frame (the DH base, what
`getActualTCPPose` reports), unlike ros `ur_description` where `base_link` is rotated by
pi about z from `base`. Each link frame sits on its joint axis (z) after the joint's
rotation; joint origins follow the DH chain exactly, so the simulator's `tool0` link pose
equals `ur5_kinematics.fk`. After `tool0` comes a pusher rod (`pusher_link`) whose rounded
tip is the `tcp` link: with the paddle across its tip it pushes a cube face and hooks
behind a drawer handle bar.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import ur5_kinematics as kin

# Pusher rod along tool0's z axis; the TCP is the centre of its rounded tip. Across the
# tip, along tool y, sits a short paddle (a capsule 5.6 cm wide): its line contact pushes a
# cube face squarely even when it meets the face a little off centre, where the round rod
# alone would spin the cube away. It still fits between the drawer's handle and front.
PUSHER_RADIUS = 0.015
PUSHER_LENGTH = 0.13  # from the flange to the tip sphere's centre
PADDLE_RADIUS = 0.016  # just proud of the rod (0.015), so the paddle, not the rod, meets the face
PADDLE_HALF_WIDTH = 0.012  # half length of the paddle axis (total width 5.6 cm)
TCP_OFFSET = np.array([0.0, 0.0, PUSHER_LENGTH])

TOOL_LINK = "pusher_link"  # the tool: a contact of it is a tool collision, of any other link an arm collision
LINK_NAMES = ("base_link", "shoulder_link", "upper_arm_link", "forearm_link",
              "wrist_1_link", "wrist_2_link", "wrist_3_link")
# Masses from ur_description (kg); gravity is compensated by ManiSkill's controllers, so
# the inertias only need to be plausible, not exact.
LINK_MASSES = (4.0, 3.7, 8.393, 2.275, 1.219, 1.219, 0.1879)


@dataclass(frozen=True)
class Capsule:
    """A capsule from p0 to p1 (in the link frame) with a radius: the collision primitive."""
    link: str
    p0: tuple
    p1: tuple
    radius: float


# Capsules in each link's frame (z on the joint axis). The lateral offsets along the joint
# axes (0.136 upper arm, 0.016 forearm, d4 at wrist 1) are those of the real arm; the DH
# chain folds them into d4, which is why the tubes are not on the frame origins.
CAPSULES = (
    Capsule("base_link", (0, 0, -0.015), (0, 0, -0.005), 0.04),
    Capsule("shoulder_link", (0, 0, -0.02), (0, 0, 0.02), 0.06),
    Capsule("upper_arm_link", (0, 0, 0.0), (0, 0, 0.136), 0.05),
    Capsule("upper_arm_link", (0, 0, 0.136), (kin.DH_A[1], 0, 0.136), 0.05),
    Capsule("forearm_link", (0, 0, 0.016), (0, 0, 0.11), 0.05),
    Capsule("forearm_link", (0, 0, 0.016), (kin.DH_A[2], 0, 0.016), 0.04),
    Capsule("wrist_1_link", (0, 0, -0.085), (0, 0, 0.0), 0.04),
    Capsule("wrist_2_link", (0, 0, -0.075), (0, 0, 0.0), 0.04),
    Capsule("wrist_3_link", (0, 0, -0.06), (0, 0, -0.04), 0.04),
    Capsule("pusher_link", (0, 0, 0.02), tuple(TCP_OFFSET), PUSHER_RADIUS),
    Capsule("pusher_link", (0, -PADDLE_HALF_WIDTH, PUSHER_LENGTH), (0, PADDLE_HALF_WIDTH, PUSHER_LENGTH),
            PADDLE_RADIUS),
)

COLORS = {
    "base_link": "0.25 0.25 0.28 1", "shoulder_link": "0.35 0.55 0.75 1",
    "upper_arm_link": "0.75 0.77 0.8 1", "forearm_link": "0.75 0.77 0.8 1",
    "wrist_1_link": "0.35 0.55 0.75 1", "wrist_2_link": "0.35 0.55 0.75 1",
    "wrist_3_link": "0.35 0.55 0.75 1", "pusher_link": "0.9 0.45 0.1 1",
}


def joint_origins() -> list[tuple[np.ndarray, np.ndarray]]:
    """(xyz, rpy) of each revolute joint's origin in its parent link frame.

    Joint i's origin is Tx(a_{i-1}) Rx(alpha_{i-1}) Tz(d_i), so that link frame i times
    Rz(q_i) reproduces the DH chain T_1 ... T_i.
    """
    out = []
    for i in range(6):
        a_prev = kin.DH_A[i - 1] if i else 0.0
        al_prev = kin.DH_ALPHA[i - 1] if i else 0.0
        d = kin.DH_D[i]
        xyz = np.array([a_prev, -math.sin(al_prev) * d, math.cos(al_prev) * d])
        out.append((xyz, np.array([al_prev, 0.0, 0.0])))
    return out


def _segment_origin(p0, p1):
    """Origin (xyz, rpy) and length of a z-aligned primitive spanning p0 -> p1."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    v = p1 - p0
    length = float(np.linalg.norm(v))
    centre = (p0 + p1) / 2
    if length < 1e-12:
        return centre, np.zeros(3), 0.0
    u = v / length
    # Rotate z onto u: pitch about y then yaw about z (URDF rpy = fixed-axis x, y, z).
    pitch = math.atan2(math.hypot(u[0], u[1]), u[2])
    yaw = math.atan2(u[1], u[0])
    return centre, np.array([0.0, pitch, yaw]), length


def _fmt(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in v)


def urdf_text() -> str:
    """The UR5 + pusher URDF, as a string."""
    lines = ['<?xml version="1.0"?>', '<robot name="ur5_pusher">']
    links = list(LINK_NAMES) + ["tool0", TOOL_LINK, "tcp"]
    masses = dict(zip(LINK_NAMES, LINK_MASSES), tool0=0.001, pusher_link=0.1, tcp=0.001)
    for name in links:
        lines.append(f'  <link name="{name}">')
        caps = [c for c in CAPSULES if c.link == name]
        m = masses[name]
        # Plausible isotropic inertia about the link origin (see LINK_MASSES note).
        r = max([0.5 * float(np.linalg.norm(np.subtract(c.p1, c.p0))) + c.radius for c in caps] or [0.02])
        i_iso = 0.4 * m * r * r
        lines.append(f'    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="{m:.6g}"/>'
                     f'<inertia ixx="{i_iso:.6g}" ixy="0" ixz="0" iyy="{i_iso:.6g}" iyz="0" izz="{i_iso:.6g}"/></inertial>')
        for c in caps:
            xyz, rpy, length = _segment_origin(c.p0, c.p1)
            geom = f'<capsule radius="{c.radius:.6g}" length="{length:.6g}"/>'
            origin = f'<origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>'
            lines.append(f'    <visual>{origin}<geometry>{geom}</geometry>'
                         f'<material name="{name}_mat"><color rgba="{COLORS[name]}"/></material></visual>')
            lines.append(f'    <collision>{origin}<geometry>{geom}</geometry></collision>')
        lines.append('  </link>')
    for i, (xyz, rpy) in enumerate(joint_origins()):
        lines.append(
            f'  <joint name="{kin.JOINT_NAMES[i]}" type="revolute">'
            f'<parent link="{LINK_NAMES[i]}"/><child link="{LINK_NAMES[i + 1]}"/>'
            f'<origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/><axis xyz="0 0 1"/>'
            f'<limit lower="{kin.JOINT_LOWER[i]:.9g}" upper="{kin.JOINT_UPPER[i]:.9g}" '
            f'effort="{kin.JOINT_EFFORT_LIMIT[i]:.6g}" velocity="{kin.JOINT_VELOCITY_LIMIT[i]:.9g}"/>'
            f'<dynamics damping="0" friction="0"/></joint>')
    lines.append('  <joint name="wrist_3_link-tool0_fixed_joint" type="fixed"><parent link="wrist_3_link"/>'
                 '<child link="tool0"/><origin xyz="0 0 0" rpy="0 0 0"/></joint>')
    lines.append('  <joint name="tool0-pusher_fixed_joint" type="fixed"><parent link="tool0"/>'
                 '<child link="pusher_link"/><origin xyz="0 0 0" rpy="0 0 0"/></joint>')
    lines.append(f'  <joint name="pusher-tcp_fixed_joint" type="fixed"><parent link="pusher_link"/>'
                 f'<child link="tcp"/><origin xyz="{_fmt(TCP_OFFSET)}" rpy="0 0 0"/></joint>')
    lines.append('</robot>')
    return "\n".join(lines) + "\n"
