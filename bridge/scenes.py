"""Each task's scene as the bridge sees it, in one place per task.

A scene layout says:
- where the ArUco markers are glued on the task's bodies (`mounts`: the marker frame of
  bridge.aruco in the body's frame, the length of its black square and its white quiet
  zone in cells); perception (bridge.perception) goes from marker to body with it, and the
  twin (bridge.twin) glues its markers the same way;
- where the twin's camera stands (`camera_eye`, `camera_target`, base frame);
- how the perceived bodies ({role: 4x4 in the robot's base frame}) and the robot's joints
  become the mirror's initial condition (`scene_ic`), and which IC entry the mirror's
  perception margin moves (`object_key`);
- which bodies of the task's ManiSkill scene the roles are, and what the twin's
  discrepancies act on (`twin_ic`, `twin_bodies`, `twin_object`).

Pushing: the wall stands at its nominal place, so its marker fixes where the robot's base
stands (`robot_base`, a translation); the cube goes where it was seen and the goal lies the
push distance beyond its start. Drawer: the cabinet is the IC (it moves between ICs), so
nothing in the scene fixes the base: the base frame is the mirror's scene frame, the
cabinet goes where its marker puts it and the drawer's opening is the drawer marker's
offset along the cabinet's axis.
"""
from __future__ import annotations

import numpy as np

from actors.sapien_handles import entities
from cbl_core.errors import CBLError

PUSH_TASKS = ("CBL-CubePushSimple-v0", "CBL-CubePushDifficult-v0")
DRAWER_TASK = "CBL-DrawerPull-v0"
SCENE_TASKS = PUSH_TASKS + (DRAWER_TASK,)  # the tasks whose marker layout the bridge knows


def _rotation(x, y, z) -> np.ndarray:
    """4x4 with the marker's x, y, z axes (columns) given in the body's frame."""
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, z])
    return T


def _at(T: np.ndarray, p) -> np.ndarray:
    T = T.copy()
    T[:3, 3] = p
    return T


UP = _rotation([1, 0, 0], [0, 1, 0], [0, 0, 1])                   # facing +z, image up = +y
FACING_PLUS_X = _rotation([0, 1, 0], [0, 0, 1], [1, 0, 0])        # image up = +z
FACING_MINUS_X = _rotation([0, -1, 0], [0, 0, 1], [-1, 0, 0])     # image up = +z
TILTED_TO_MINUS_X = _rotation([0, -1, 0], np.array([1, 0, 1]) / np.sqrt(2), np.array([-1, 0, 1]) / np.sqrt(2))
# On a plate on the tool, 3 cm down the rod and 5 cm beside it (-y), facing up the rod.
TOOL_MOUNT = (_at(_rotation([1, 0, 0], [0, -1, 0], [0, 0, -1]), [0.0, -0.05, 0.03]), 0.04, 1.0)


class PushScene:
    object_key = "cube_xy"
    # Low in front of the workspace (+x), looking back along the push at the cube's front
    # face and the wall's far end, which the tool (behind the cube and over it) never hides.
    camera_eye, camera_target = (1.05, 0.05, 0.40), (0.50, -0.04, 0.05)

    def __init__(self, task: str):
        from actors.tasks import cube_push_simple as push

        self.task = task
        self.push_distance, self.wall_centre = push.PUSH_DISTANCE, np.array(push.WALL_CENTRE)
        self.mounts = {
            # on the table beside the push, fixed to the robot's base (pose_in_base of M.yaml),
            # where the camera sees it past the arm
            "base": (_at(UP, [0.55, 0.16, 0.0005]), 0.08, 1.0),
            # on a plate across the wall's far end, facing the camera
            "obstacle": (_at(FACING_PLUS_X, [push.WALL_HALF[0] + 0.0005, 0.0, 0.0]), 0.08, 1.0),
            # on the cube's front face, which the camera sees and the tool (pushing the back
            # face, and over the top) never hides; as large as the face allows
            "object": (_at(FACING_PLUS_X, [push.CUBE_HALF + 0.0005, 0.0, 0.0]), 0.032, 0.5),
            "end_effector": TOOL_MOUNT,
        }

    def scene_ic(self, bodies: dict, q, first: dict | None = None) -> dict:
        """The mirror's IC; `first`, the episode's first IC, keeps its goal (the goal does
        not move while the cube does)."""
        base = self.wall_centre - bodies["obstacle"][:3, 3]
        base[2] = 0.0  # the base stands on the table, as the scene has it
        cube = base[:2] + bodies["object"][:2, 3]
        goal = cube + np.array([self.push_distance, 0.0]) if first is None else np.asarray(first["goal_xy"], float)
        return {"robot_base": base.tolist(), "cube_xy": cube.tolist(), "goal_xy": goal.tolist(),
                "robot_qpos": np.asarray(q, float).tolist()}

    # ------------------------------------------------------------------ the twin's scene
    def twin_ic(self, u, object_offset) -> dict:
        """The IC the twin's env drew at its reset, its object moved by `object_offset`."""
        cube = u.cube.pose.raw_pose[0, :2].cpu().numpy().astype(float)
        return {"cube_xy": (cube + np.asarray(object_offset)).tolist(),
                "goal_xy": u.goal_xy().tolist()}

    def twin_bodies(self, u) -> dict:
        return {"obstacle": u.wall, "object": u.cube}

    def twin_object(self, u):
        """The physx body whose mass and friction the twin changes."""
        import sapien

        return entities(u.cube)[0].find_component_by_type(sapien.physx.PhysxRigidDynamicComponent)


class DrawerScene:
    object_key = "cabinet_xy"
    # On the robot's right (-y), above and behind the tool, looking past it at the cabinet's
    # front: the markers there face the robot (-x), and the tool hooks the handle's middle.
    camera_eye, camera_target = (0.0, -0.65, 0.60), (0.50, -0.10, 0.14)

    def __init__(self, task: str = DRAWER_TASK):
        from actors.tasks import drawer_pull as drawer

        self.task, self.drawer = task, drawer
        front = -drawer.DRAWER_HALF[0] - 0.0005  # the drawer's front face, in the drawer link's frame
        self.mounts = {
            # on the table to the robot's right, short of the nearest cabinet corner
            "base": (_at(UP, [0.40, -0.22, 0.0005]), 0.08, 1.0),
            # on a plate on the cabinet's top, near its front right corner, tilted 45 degrees
            # up towards the camera (the open drawer hides the front under it from above)
            "obstacle": (_at(TILTED_TO_MINUS_X, [0.07, -0.12, drawer.BODY_HEIGHT + 0.03]), 0.06, 1.0),
            # on the drawer's front, right of the handle bar (which ends at y = -0.08)
            "object": (_at(FACING_MINUS_X, [front, -0.125, 0.0]), 0.065, 0.5),
            "end_effector": TOOL_MOUNT,
        }

    def scene_ic(self, bodies: dict, q, first: dict | None = None) -> dict:
        """The mirror's IC: the cabinet's frame (its front face's bottom edge) from the
        cabinet body, the drawer's opening from where the drawer link sits in that frame
        (at DRAWER_HALF[0] - opening along x, closed at 0)."""
        d = self.drawer
        T_cab = bodies["obstacle"]
        yaw = float(np.arctan2(T_cab[1, 0], T_cab[0, 0]))
        local = np.linalg.solve(T_cab, bodies["object"][:, 3])
        opening = float(np.clip(d.DRAWER_HALF[0] - local[0], 0.0, d.DRAWER_TRAVEL))
        return {"cabinet_xy": T_cab[:2, 3].tolist(), "cabinet_yaw": yaw, "drawer_qpos": opening,
                "robot_qpos": np.asarray(q, float).tolist()}

    # ------------------------------------------------------------------ the twin's scene
    def twin_ic(self, u, object_offset) -> dict:
        origin, yaw = (v[0].cpu().numpy().astype(float) for v in u.cabinet_frame())
        return {"cabinet_xy": (origin[:2] + np.asarray(object_offset)).tolist(), "cabinet_yaw": float(yaw)}

    def twin_bodies(self, u) -> dict:
        return {"obstacle": u.cabinet_body, "object": u.drawer}

    def twin_object(self, u):
        return entities(u.drawer)[0]


def scene_for(task: str):
    """The layout of `task`'s scene; a one-line error for a task the bridge does not know."""
    if task in PUSH_TASKS:
        return PushScene(task)
    if task == DRAWER_TASK:
        return DrawerScene(task)
    raise CBLError(f"the bridge knows the scenes of {', '.join(SCENE_TASKS)}, not {task!r}")
