"""CBL-DrawerPull-v0: hook the pusher behind a drawer's handle bar and pull it open.

Scene (UR base frame, metres): table top at z=0 and a cabinet built from boxes: a fixed
body (0.30 deep, 0.40 wide, 0.26 tall) with a drawer on a prismatic joint (travel
0..0.25) in its upper half. The handle is a horizontal bar along the drawer's front,
standing 5 cm proud of it, so the rod can drop into the gap and pull. The cabinet frame
has its origin at the middle of the front face's bottom edge, +x pointing into the
cabinet (away from the robot), so opening moves the drawer along -x.

Initial condition (uniform, by seed; override with `reset(options={"initial_condition":
{...}})`):
- `cabinet_xy`: front face at x in [0.50, 0.58], y in [-0.10, 0.10],
- `cabinet_yaw`: in [-0.2, 0.2] rad about z,
- `robot_qpos`: rest plus U(+-0.01) rad per joint.
Training's ICs (`options["training_ics"]`) come from these ranges widened by
`training_margin`: 2.5 cm in x and y, 0.02 rad in yaw.

Success: drawer opened by at least OPEN_SUCCESS (0.15 m) with no robot contact with the
cabinet body or the table (contact with the drawer and handle is the task). Target for
x_g: the middle of the handle bar.
"""
from __future__ import annotations

import numpy as np
import sapien
import torch

from mani_skill.utils.registration import register_env
from mani_skill.utils.structs import Pose

from cbl_core.ur5_collision import Box

from .common import CBLTaskEnv, yaw_quat

BODY_DEPTH, BODY_HALF_WIDTH, BODY_HEIGHT = 0.30, 0.20, 0.26
PANEL = 0.01  # half thickness of the body's plates
DRAWER_HALF = (0.13, 0.18, 0.05)  # solid drawer box
DRAWER_CENTRE_Z = 0.18
DRAWER_TRAVEL = 0.25
HANDLE_STANDOFF = 0.07  # from the drawer front to the bar's centre
HANDLE_HALF = (0.0075, 0.08, 0.0075)
OPEN_SUCCESS = 0.15


def body_plates() -> list:
    """The cabinet body's plates as (centre, half size) boxes in the cabinet frame: the
    scene builds them, and the constraint checks the tool against them (`ic_obstacles`)."""
    d, w, h, t = BODY_DEPTH, BODY_HALF_WIDTH, BODY_HEIGHT, PANEL
    dz0 = DRAWER_CENTRE_Z - DRAWER_HALF[2] - 2 * t  # shelf below the drawer
    return [
        ((d / 2, 0, t), (d / 2, w, t)),                      # bottom
        ((d / 2, 0, h - t), (d / 2, w, t)),                  # top
        ((d / 2, w - t, h / 2), (d / 2, t, h / 2)),          # left side
        ((d / 2, -w + t, h / 2), (d / 2, t, h / 2)),         # right side
        ((d - t, 0, h / 2), (t, w, h / 2)),                  # back
        ((d / 2, 0, dz0 + t), (d / 2, w, t)),                # shelf
        ((t, 0, (dz0 + 2 * t) / 2), (t, w, (dz0 + 2 * t) / 2)),  # front below the shelf
    ]


def _mat(rgba):
    return sapien.render.RenderMaterial(base_color=list(rgba))


@register_env("CBL-DrawerPull-v0", max_episode_steps=200)
class DrawerPullEnv(CBLTaskEnv):
    cabinet_x_range = (0.50, 0.58)
    cabinet_y_range = (-0.10, 0.10)
    cabinet_yaw_range = (-0.2, 0.2)
    # x, y (m), yaw (rad): the bridge's Table II twin puts the cabinet 1.8 cm off its sampled
    # place in the base frame (object and base offsets), and perception adds a few mm and a
    # fraction of a degree. Trained only on the ranges, the policies solved every IC inside
    # them and 10 to 15 of 15 up to 1.5 cm past an edge (docs/results.md).
    training_margin = (0.025, 0.025, 0.02)

    # ----------------------------------------------------------------- scene
    def _load_scene(self, options: dict):
        self._load_table()
        builder = self.scene.create_articulation_builder()
        body = builder.create_link_builder()
        body.set_name("cabinet_body")
        wood = _mat((0.55, 0.35, 0.2, 1))
        for centre, half in body_plates():
            body.add_box_collision(sapien.Pose(p=list(centre)), half_size=list(half))
            body.add_box_visual(sapien.Pose(p=list(centre)), half_size=list(half), material=wood)

        drawer = builder.create_link_builder(body)
        drawer.set_name("drawer")
        drawer.set_joint_name("drawer_joint")
        # The prismatic axis is the joint frame's x: point it out of the cabinet (-x).
        drawer.set_joint_properties(
            "prismatic", limits=[[0.0, DRAWER_TRAVEL]],
            pose_in_parent=sapien.Pose(p=[DRAWER_HALF[0], 0, DRAWER_CENTRE_Z], q=[0, 0, 0, 1]),
            pose_in_child=sapien.Pose(q=[0, 0, 0, 1]), friction=0.0, damping=2.0)
        drawer.add_box_collision(half_size=list(DRAWER_HALF))
        drawer.add_box_visual(half_size=list(DRAWER_HALF), material=_mat((0.8, 0.65, 0.45, 1)))
        metal = _mat((0.2, 0.2, 0.22, 1))
        bar = sapien.Pose(p=[-DRAWER_HALF[0] - HANDLE_STANDOFF, 0, 0])
        drawer.add_box_collision(bar, half_size=list(HANDLE_HALF))
        drawer.add_box_visual(bar, half_size=list(HANDLE_HALF), material=metal)
        post_half = [HANDLE_STANDOFF / 2, HANDLE_HALF[2], HANDLE_HALF[2]]
        for y in (-HANDLE_HALF[1] + HANDLE_HALF[2], HANDLE_HALF[1] - HANDLE_HALF[2]):
            post = sapien.Pose(p=[-DRAWER_HALF[0] - HANDLE_STANDOFF / 2, y, 0])
            drawer.add_box_collision(post, half_size=post_half)
            drawer.add_box_visual(post, half_size=post_half, material=metal)
        builder.set_initial_pose(sapien.Pose(p=[0.55, 0, 0]))
        self.cabinet = builder.build(name="cabinet", fix_root_link=True)
        self.cabinet_body = self.cabinet.links_map["cabinet_body"]
        self.drawer = self.cabinet.links_map["drawer"]
        self.drawer_joint = self.cabinet.joints_map["drawer_joint"]
        self._register_obstacles([self.cabinet_body, self.table])

    # ----------------------------------------------------------------- episodes
    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            ic = (options or {}).get("initial_condition", {})
            self._initialize_robot(env_idx, options)
            s = self._uniform(env_idx,
                              [self.cabinet_x_range[0], self.cabinet_y_range[0], self.cabinet_yaw_range[0]],
                              [self.cabinet_x_range[1], self.cabinet_y_range[1], self.cabinet_yaw_range[1]],
                              options)
            xy = self._ic_value(ic, "cabinet_xy", s[:, :2])
            yaw = self._ic_value(ic, "cabinet_yaw", s[:, 2:3])[:, 0]
            b = len(env_idx)
            p = torch.cat([xy, torch.zeros((b, 1))], -1)
            self.cabinet.set_pose(Pose.create_from_pq(p=p, q=yaw_quat(yaw)))
            # The cabinet only moves at episode start: keep its frame so per-step
            # quantities (handle, obstacle box) need just the drawer's joint position.
            if not hasattr(self, "_cab_origin"):
                self._cab_origin = torch.zeros((self.num_envs, 3))
                self._cab_yaw = torch.zeros(self.num_envs)
            self._cab_origin[env_idx] = p
            self._cab_yaw[env_idx] = yaw
            opening = self._ic_value(ic, "drawer_qpos", torch.zeros((b, 1)))
            self.cabinet.set_qpos(opening)
            self.cabinet.set_qvel(torch.zeros((b, 1)))

    # ----------------------------------------------------------------- evaluation
    def drawer_opening(self) -> torch.Tensor:
        return self.cabinet.get_qpos()[:, 0]

    def _task_success(self) -> torch.Tensor:
        self._opening = self.drawer_opening()  # reused by _task_info and _task_obs this step
        return self._opening >= OPEN_SUCCESS

    def _task_info(self) -> dict:
        return {"drawer_opening": self._opening}

    # ----------------------------------------------------------------- observations
    def cabinet_frame(self):
        """(origin (B,3), yaw (B,)) of the cabinet frame in the base frame."""
        return self._cab_origin, self._cab_yaw

    def handle_position(self, opening: torch.Tensor | None = None) -> torch.Tensor:
        """Middle of the handle bar; it moves with the drawer along the cabinet's -x."""
        opening = self.drawer_opening() if opening is None else opening
        c, s = torch.cos(self._cab_yaw), torch.sin(self._cab_yaw)
        x = -HANDLE_STANDOFF - opening  # the drawer front sits at cabinet x = -opening
        return self._cab_origin + torch.stack(
            [c * x, s * x, torch.full_like(x, DRAWER_CENTRE_Z)], -1)

    def _obstacle_boxes(self):
        return [(_BodyBox(self), (BODY_DEPTH / 2, BODY_HALF_WIDTH, BODY_HEIGHT / 2))]

    def ic_obstacles(self) -> list:
        """The cabinet body's plates where this IC put them (the first env), as boxes in
        the base frame: the obstacle that moves between ICs, for the pose constraint."""
        origin, yaw = (v[0].cpu().numpy().astype(float) for v in self.cabinet_frame())
        c, s = np.cos(float(yaw)), np.sin(float(yaw))
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return [Box(f"cabinet_plate_{i}", tuple(origin + rot @ np.asarray(centre)), half, rot)
                for i, (centre, half) in enumerate(body_plates())]

    def _target_position(self):
        return self.handle_position()

    def _task_obs(self, info):
        opening = info["drawer_opening"]
        return dict(drawer_qpos=opening[:, None], handle_pos=self.handle_position(opening),
                    cabinet_pose=torch.cat([self._cab_origin, self._cab_yaw[:, None]], -1))

    # ----------------------------------------------------------------- reward
    def _task_progress(self, info):
        return torch.clamp(info["drawer_opening"] / OPEN_SUCCESS, 0, 1)


class _BodyBox:
    """The cabinet body's bounding box as an object with a `.pose`, for x_o."""

    def __init__(self, env: DrawerPullEnv):
        self.env = env

    @property
    def pose(self):
        origin, yaw = self.env.cabinet_frame()
        c, s = torch.cos(yaw), torch.sin(yaw)
        local = torch.tensor([BODY_DEPTH / 2, 0, BODY_HEIGHT / 2], device=origin.device)
        centre = origin + torch.stack([c * local[0] - s * local[1], s * local[0] + c * local[1],
                                       local[2].expand_as(c)], -1)
        return Pose.create_from_pq(p=centre, q=yaw_quat(yaw))
