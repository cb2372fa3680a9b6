"""CBL-CubePushSimple-v0: push a cube along a wall to a goal region on the table.

Scene (UR base frame, metres): table top at z=0; a wall along x (x 0.25..0.75, face at
y = WALL_FACE_Y, 0.18 m tall) on the robot's right of the push path; a 4 cm cube; a
flat green goal disc (visual only). The pusher rod presses the cube's -x face and
drives it along +x, parallel to the wall.

Initial condition (uniform, by seed; override any entry with
`reset(options={"initial_condition": {...}})`):
- `cube_xy`: x in [0.38, 0.48], y = WALL_FACE_Y + half cube + gap, gap in GAP_RANGE
  (simple: 5..8 cm between the wall and the cube's side, so a vertical tool clears it),
- `goal_xy`: the cube's start plus PUSH_DISTANCE (0.15 m) along +x,
- `robot_qpos`: the rest configuration plus U(+-0.01) rad on every joint.

Success: cube centre within GOAL_TOLERANCE (2.5 cm, in xy) of the goal, with no robot
contact with the wall or the table during the episode. Target for x_g: the cube centre.
"""
from __future__ import annotations

import numpy as np
import sapien
import torch

from mani_skill.utils.registration import register_env
from mani_skill.utils.structs import Pose

from .common import CBLTaskEnv

CUBE_HALF = 0.02
WALL_HALF = (0.25, 0.01, 0.09)
WALL_FACE_Y = -0.08
WALL_CENTRE = (0.5, WALL_FACE_Y - WALL_HALF[1], WALL_HALF[2])  # the wall's face at WALL_FACE_Y
PUSH_DISTANCE = 0.15
GOAL_TOLERANCE = 0.025


@register_env("CBL-CubePushSimple-v0", max_episode_steps=150)
class CubePushSimpleEnv(CBLTaskEnv):
    cube_x_range = (0.38, 0.48)
    gap_range = (0.05, 0.08)

    # ----------------------------------------------------------------- scene
    def _load_scene(self, options: dict):
        self._load_table()
        self.wall = self._build_box("wall", WALL_HALF, (0.55, 0.58, 0.62, 1),
                                    sapien.Pose(p=list(WALL_CENTRE)))
        self.cube = self._build_box("cube", [CUBE_HALF] * 3, (0.1, 0.25, 0.8, 1),
                                    sapien.Pose(p=[0.45, 0.0, CUBE_HALF]), body_type="dynamic")
        builder = self.scene.create_actor_builder()
        builder.add_cylinder_visual(radius=GOAL_TOLERANCE + CUBE_HALF, half_length=5e-4,
                                    material=sapien.render.RenderMaterial(base_color=[0.1, 0.8, 0.2, 1]),
                                    pose=sapien.Pose(q=[0.7071068, 0, 0.7071068, 0]))
        builder.initial_pose = sapien.Pose(p=[0.6, 0, 5e-4])
        self.goal_region = builder.build_kinematic(name="goal_region")
        self._register_obstacles([self.wall, self.table])

    # ----------------------------------------------------------------- episodes
    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            ic = (options or {}).get("initial_condition", {})
            self._initialize_robot(env_idx, options)
            sampled = self._uniform(env_idx, [self.cube_x_range[0], self.gap_range[0]],
                                    [self.cube_x_range[1], self.gap_range[1]])
            cube_xy = torch.stack([sampled[:, 0], WALL_FACE_Y + CUBE_HALF + sampled[:, 1]], -1)
            cube_xy = self._ic_value(ic, "cube_xy", cube_xy)
            goal_xy = self._ic_value(ic, "goal_xy", cube_xy + torch.tensor([PUSH_DISTANCE, 0.0]))
            b = len(env_idx)
            z = torch.full((b, 1), CUBE_HALF)
            self.cube.set_pose(Pose.create_from_pq(p=torch.cat([cube_xy, z], -1)))
            self.cube.set_linear_velocity(torch.zeros((b, 3)))
            self.cube.set_angular_velocity(torch.zeros((b, 3)))
            self.goal_region.set_pose(Pose.create_from_pq(p=torch.cat([goal_xy, z * 0 + 5e-4], -1)))
            if not hasattr(self, "_goal_xy"):
                self._goal_xy = torch.zeros((self.num_envs, 2))
            self._goal_xy[env_idx] = goal_xy

    def goal_xy(self) -> np.ndarray:
        """The first env's goal (x, y) as drawn at its reset (the bridge's twin reports it)."""
        return self._goal_xy[0].cpu().numpy().astype(float)

    # ----------------------------------------------------------------- evaluation
    def _task_success(self) -> torch.Tensor:
        self._cube_raw = self.cube.pose.raw_pose  # reused by _task_info and _task_obs this step
        cube = self._cube_raw[:, :3]
        dist = torch.linalg.norm(self._goal_xy - cube[:, :2], dim=-1)
        return (dist < GOAL_TOLERANCE) & (cube[:, 2] < CUBE_HALF + 0.01)

    def _task_info(self) -> dict:
        return {"cube_to_goal_dist": torch.linalg.norm(self._goal_xy - self._cube_raw[:, :2], dim=-1)}

    # ----------------------------------------------------------------- observations
    def _obstacle_boxes(self):
        return [(self.wall, WALL_HALF)]

    def _target_position(self):
        return self.cube.pose.p

    def _task_obs(self, info):
        z = torch.full((self.num_envs, 1), 5e-4, device=self.device)
        return dict(cube_pose=self._cube_raw, goal_pos=torch.cat([self._goal_xy, z], -1))

    # ----------------------------------------------------------------- reward
    def _task_progress(self, info):
        return torch.clamp(1 - info["cube_to_goal_dist"] / PUSH_DISTANCE, 0, 1)
