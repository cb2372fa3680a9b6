"""CBL-CubePushShelf-v0: push a cube in a direction that varies, on under a low shelf.

The task where HAP's mechanism has something to do (issue 29): the shelf's board hangs
low over the far part of the table, so to push the cube under it the tool must lean
forward (the tip under the board, the wrist in front of it), and the wrist, the forearm
and the tool, not only the tool, can strike the board's front edge. Its HAP task space
spans the orientations a user would give such a skill (roll +-90, pitch +-45, yaw +-90
degrees, actors/hap_spaces.py), wide enough for several IK branches.

The shelf unit's frame also runs a beam over the robot, at the height the elbow reaches
when the upper arm stands upright. The arm works with its elbow in front of the beam (the
posture this task starts in, START_QPOS, and its demonstrations keep), and cannot swing
it over to the other side: the UR5 agent's rest keyframe, the other tasks' start, stands
its upper arm up under the beam. Tool poses near the base are then reached only in
other postures (the other shoulder, or the elbow down by the table), which HAP puts in
subspaces of their own; every such pose still has a valid IK solution, so the baseline
admits it, and a skill that explores toward the base from the front posture strikes the
beam with its upper arm or jumps posture (docs/hap.md measures the split).

Scene (UR base frame, metres): table top at z=0; a shelf: a board (bottom at BOARD_Z,
x SHELF_FRONT_X..+0.24, y +-0.22) on a back panel; the overhead beam (BEAM_CENTRE,
BEAM_HALF); a 4 cm cube; a flat green goal disc (visual only).

Initial condition (uniform, by seed; each drawn independently; override any entry with
`reset(options={"initial_condition": {...}})`):
- `cube_xy`: x in CUBE_X_RANGE, y in CUBE_Y_RANGE, in front of the shelf,
- `push_yaw`: the push direction, -30..+30 degrees about z from +x,
- `push_distance`: 0.10..0.20 m; `goal_xy` = the cube's start plus the distance along
  the direction (given explicitly, it overrides both),
- `robot_qpos`: START_QPOS (elbow in front of the beam) plus U(+-0.01) rad on every joint.

The longer pushes end with the cube under the board (its front edge at x = SHELF_FRONT_X, 0.74).

Success: cube centre within GOAL_TOLERANCE (2.5 cm, in xy) of the goal, with no robot
contact with the shelf or the table during the episode. Target for x_g: the cube centre;
obstacle for x_o: the board.
"""
from __future__ import annotations

import numpy as np
import sapien
import torch

from mani_skill.utils.registration import register_env
from mani_skill.utils.structs import Pose

from .common import CBLTaskEnv
from .cube_push_simple import CUBE_HALF, GOAL_TOLERANCE

BOARD_Z = 0.14  # the board's underside: 10 cm of room over the cube's top
SHELF_FRONT_X = 0.74
BOARD_HALF = (0.12, 0.22, 0.01)
BOARD_CENTRE = (SHELF_FRONT_X + BOARD_HALF[0], 0.0, BOARD_Z + BOARD_HALF[2])
BACK_HALF = (0.01, 0.22, (BOARD_Z + 2 * BOARD_HALF[2]) / 2)
BACK_CENTRE = (SHELF_FRONT_X + 2 * BOARD_HALF[0] + BACK_HALF[0], 0.0, BACK_HALF[2])
CUBE_X_RANGE = (0.56, 0.62)
CUBE_Y_RANGE = (-0.10, 0.10)
PUSH_YAW_RANGE = (-np.pi / 6, np.pi / 6)
PUSH_DISTANCE_RANGE = (0.10, 0.20)
# The beam over the robot: its underside 45 cm above the base, 5 cm deep in x, directly
# over the shoulder, where the elbow passes (at about 0.51 m) when the upper arm stands
# upright. The demonstrations' elbow clears it by 1 mm to 6 cm (20 ICs).
BEAM_CENTRE = (0.0, 0.0, 0.55)
BEAM_HALF = (0.025, 0.30, 0.10)
# tool0 at (0.46, 0, 0.30) pointing down, the elbow in front of the beam: the IK solution
# of that pose nearest the configuration the HAP roadmap locks to its neighbour (the
# roadmap's posture, docs/hap.md; its mirror image through the shoulder, q1 = 0.24, is a
# subspace of its own). The agent's rest keyframe stands the upper arm up under the beam.
START_QPOS = (2.902, -1.1794, 1.4364, 1.3138, 1.5708, 1.3312)


@register_env("CBL-CubePushShelf-v0", max_episode_steps=150)
class CubePushShelfEnv(CBLTaskEnv):
    render_eye = (0.45, 1.25, 0.95)
    render_target = (0.40, 0.0, 0.18)
    rest_qpos = START_QPOS

    # ----------------------------------------------------------------- scene
    def _load_scene(self, options: dict):
        self._load_table()
        wood = (0.62, 0.48, 0.33, 1)
        self.board = self._build_box("shelf_board", BOARD_HALF, wood, sapien.Pose(p=list(BOARD_CENTRE)))
        self.back = self._build_box("shelf_back", BACK_HALF, wood, sapien.Pose(p=list(BACK_CENTRE)))
        self.beam = self._build_box("beam", BEAM_HALF, wood, sapien.Pose(p=list(BEAM_CENTRE)))
        self.cube = self._build_box("cube", [CUBE_HALF] * 3, (0.1, 0.25, 0.8, 1),
                                    sapien.Pose(p=[0.59, 0.0, CUBE_HALF]), body_type="dynamic")
        builder = self.scene.create_actor_builder()
        builder.add_cylinder_visual(radius=GOAL_TOLERANCE + CUBE_HALF, half_length=5e-4,
                                    material=sapien.render.RenderMaterial(base_color=[0.1, 0.8, 0.2, 1]),
                                    pose=sapien.Pose(q=[0.7071068, 0, 0.7071068, 0]))
        builder.initial_pose = sapien.Pose(p=[0.68, 0, 5e-4])
        self.goal_region = builder.build_kinematic(name="goal_region")
        self._register_obstacles([self.board, self.back, self.beam, self.table])

    # ----------------------------------------------------------------- episodes
    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            ic = (options or {}).get("initial_condition", {})
            self._initialize_robot(env_idx, options)
            lo = [CUBE_X_RANGE[0], CUBE_Y_RANGE[0], PUSH_YAW_RANGE[0], PUSH_DISTANCE_RANGE[0]]
            hi = [CUBE_X_RANGE[1], CUBE_Y_RANGE[1], PUSH_YAW_RANGE[1], PUSH_DISTANCE_RANGE[1]]
            sampled = self._uniform(env_idx, lo, hi)
            cube_xy = self._ic_value(ic, "cube_xy", sampled[:, :2])
            yaw = self._ic_value(ic, "push_yaw", sampled[:, 2:3])
            dist = self._ic_value(ic, "push_distance", sampled[:, 3:4])
            direction = torch.cat([torch.cos(yaw), torch.sin(yaw)], -1)
            goal_xy = self._ic_value(ic, "goal_xy", cube_xy + dist * direction)
            b = len(env_idx)
            z = torch.full((b, 1), CUBE_HALF)
            self.cube.set_pose(Pose.create_from_pq(p=torch.cat([cube_xy, z], -1)))
            self.cube.set_linear_velocity(torch.zeros((b, 3)))
            self.cube.set_angular_velocity(torch.zeros((b, 3)))
            self.goal_region.set_pose(Pose.create_from_pq(p=torch.cat([goal_xy, z * 0 + 5e-4], -1)))
            if not hasattr(self, "_goal_xy"):
                self._goal_xy = torch.zeros((self.num_envs, 2))
                self._start_xy = torch.zeros((self.num_envs, 2))
            self._goal_xy[env_idx] = goal_xy
            self._start_xy[env_idx] = cube_xy

    def push_plan(self) -> tuple[np.ndarray, np.ndarray]:
        """(cube start xy, goal xy) of the first env: the demonstrator's privileged view."""
        return (self._start_xy[0].cpu().numpy().astype(float), self._goal_xy[0].cpu().numpy().astype(float))

    # ----------------------------------------------------------------- evaluation
    def _task_success(self) -> torch.Tensor:
        self._cube_raw = self.cube.pose.raw_pose  # reused by _task_info and _task_obs this step
        cube = self._cube_raw[:, :3]
        dist = torch.linalg.norm(self._goal_xy - cube[:, :2], dim=-1)
        return (dist < GOAL_TOLERANCE) & (cube[:, 2] < CUBE_HALF + 0.01)

    def _task_info(self) -> dict:
        to_goal = self._goal_xy - self._cube_raw[:, :2]
        # x_goal (skill_episode.EpisodeConfig.goal_obs): the goal from the cube, in the plane
        x_goal = torch.cat([to_goal, torch.zeros_like(to_goal[:, :1])], -1)
        return {"cube_to_goal_dist": torch.linalg.norm(to_goal, dim=-1), "x_goal": x_goal}

    # ----------------------------------------------------------------- observations
    def _obstacle_boxes(self):
        return [(self.board, BOARD_HALF)]

    def _target_position(self):
        return self.cube.pose.p

    def _task_obs(self, info):
        z = torch.full((self.num_envs, 1), 5e-4, device=self.device)
        return dict(cube_pose=self._cube_raw, goal_pos=torch.cat([self._goal_xy, z], -1))

    # ----------------------------------------------------------------- reward
    def _task_progress(self, info):
        total = torch.linalg.norm(self._goal_xy - self._start_xy, dim=-1).clamp_min(1e-6)
        return torch.clamp(1 - info["cube_to_goal_dist"] / total, 0, 1)
