"""CBL-CubePushShelf-v0: push a cube in a direction that varies, on under a low shelf.

The task where HAP's mechanism has something to do (issue 29): the shelf's board hangs
low over the far part of the table, so to push the cube under it the tool must lean
forward (the tip under the board, the wrist in front of it), and the wrist, the forearm
and the tool, not only the tool, can strike the board's front edge. Above the low board
an upper board and a cabinet reach out further, over the wrist of the deeper pushes: a
skill that explores its tool's height or orientation there strikes them with the wrist in
the posture it tracks, while another IK branch of the same poses passes (the baseline
admits them; HAP, held to its roadmap's branch, does not: docs/hap.md). Its HAP task space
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

Scene (UR base frame, metres): table top at z=0; a shelf unit: a low board (bottom at
BOARD_Z, x SHELF_FRONT_X..+0.24, y +-0.22), an upper board and a cabinet above it that
reach out to UPPER_FRONT_X, on a back panel; the overhead beam (BEAM_CENTRE, BEAM_HALF);
a 4 cm cube; a flat green goal disc (visual only).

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
# Above the low board the unit reaches 14 cm further toward the robot: an upper board
# (underside UPPER_Z) and a cabinet over it (CABINET_Z to CABINET_TOP), both from
# UPPER_FRONT_X back. They pass over the wrist of the deeper pushes, which the
# demonstrations clear by 1 cm and the GMM's trajectory by 1.7 cm (`cbl hap probe`): a
# skill that explores its orientation or its height there strikes them with the wrist.
UPPER_FRONT_X = 0.60
UPPER_Z = 0.33
CABINET_Z, CABINET_TOP = 0.42, 0.62
SHELF_BACK_X = SHELF_FRONT_X + 2 * BOARD_HALF[0]  # 0.98
UPPER_HALF = ((SHELF_BACK_X - UPPER_FRONT_X) / 2, 0.22, 0.01)
UPPER_CENTRE = ((SHELF_BACK_X + UPPER_FRONT_X) / 2, 0.0, UPPER_Z + UPPER_HALF[2])
CABINET_HALF = (UPPER_HALF[0], 0.22, (CABINET_TOP - CABINET_Z) / 2)
CABINET_CENTRE = (UPPER_CENTRE[0], 0.0, (CABINET_TOP + CABINET_Z) / 2)
BACK_HALF = (0.01, 0.22, CABINET_TOP / 2)
BACK_CENTRE = (SHELF_BACK_X + BACK_HALF[0], 0.0, BACK_HALF[2])
CUBE_X_RANGE = (0.56, 0.62)
CUBE_Y_RANGE = (-0.10, 0.10)
PUSH_YAW_RANGE = (-np.pi / 6, np.pi / 6)
PUSH_DISTANCE_RANGE = (0.10, 0.20)
# The demonstrations' push (demonstration_ic), the middle of the range.
DEMONSTRATED_DISTANCE = 0.15
# The beam over the robot: its underside 45 cm above the base, 5 cm deep in x, over the
# shoulder (3 cm behind it), where the elbow passes (at about 0.51 m) when the upper arm
# stands upright. Directly over the shoulder it excluded the grid pose nearest the skill's
# descent (every IK branch of it struck the beam), and the paper's constraint refused 9%
# of the GMM's own trajectory; 3 cm back it admits all of it (docs/results.md).
BEAM_CENTRE = (-0.03, 0.0, 0.55)
BEAM_HALF = (0.025, 0.30, 0.10)
# tool0 at (0.46, 0, 0.30) pointing down, the elbow in front of the beam: the IK solution
# of that pose nearest the configuration the HAP roadmap locks to its neighbour (the
# roadmap's posture, docs/hap.md). Its mirror image through the shoulder (q1 = 2.90, the
# upper arm on the other side of the shoulder's offset, the same shape 8 cm over) is the
# posture of the roadmap before the upper board and cabinet split it into subspaces of
# their own. The agent's rest keyframe stands the upper arm up under the beam.
START_QPOS = (0.2396, -1.9622, -1.4364, 1.8278, -1.5708, 1.8104)


@register_env("CBL-CubePushShelf-v0", max_episode_steps=150)
class CubePushShelfEnv(CBLTaskEnv):
    render_eye = (0.45, 1.25, 0.95)
    render_target = (0.40, 0.0, 0.18)
    rest_qpos = START_QPOS
    # The demonstrations show the nominal push: the cube at the middle of its range, pushed
    # straight (+x) over DEMONSTRATED_DISTANCE; only the start posture's noise varies.
    # Demonstrated over the whole range, the mixture held a component per direction at the
    # same time, whose GMR average barely pushed at all (none of 1000 training episodes
    # succeeded, docs/notebook/2026-12-24-shelf-paper-settings-not-learned.md); with the
    # cube's start drawn, its regression dipped 1 cm into the table at the push's end (90%
    # of the GMM's episodes collided).
    demonstration_ic = {"cube_xy": [float(np.mean(CUBE_X_RANGE)), float(np.mean(CUBE_Y_RANGE))],
                        "push_yaw": 0.0, "push_distance": DEMONSTRATED_DISTANCE}
    # The refinement must turn the demonstrated push by up to 30 degrees and lengthen or
    # shorten it by 5 cm: with K=5 the best means for an IC (a least-squares fit of GMR to
    # the demonstrator's own plan for it, within the paper's bounds) succeed on 7 of 20
    # held-out ICs, with K=7 on 11, with K=9 on 20 (docs/results.md).
    skill_components = 9

    # ----------------------------------------------------------------- scene
    def _load_scene(self, options: dict):
        self._load_table()
        wood = (0.62, 0.48, 0.33, 1)
        self.board = self._build_box("shelf_board", BOARD_HALF, wood, sapien.Pose(p=list(BOARD_CENTRE)))
        self.back = self._build_box("shelf_back", BACK_HALF, wood, sapien.Pose(p=list(BACK_CENTRE)))
        self.upper = self._build_box("shelf_upper", UPPER_HALF, wood, sapien.Pose(p=list(UPPER_CENTRE)))
        self.cabinet = self._build_box("shelf_cabinet", CABINET_HALF, wood, sapien.Pose(p=list(CABINET_CENTRE)))
        self.beam = self._build_box("beam", BEAM_HALF, wood, sapien.Pose(p=list(BEAM_CENTRE)))
        self.cube = self._build_box("cube", [CUBE_HALF] * 3, (0.1, 0.25, 0.8, 1),
                                    sapien.Pose(p=[0.59, 0.0, CUBE_HALF]), body_type="dynamic")
        builder = self.scene.create_actor_builder()
        builder.add_cylinder_visual(radius=GOAL_TOLERANCE + CUBE_HALF, half_length=5e-4,
                                    material=sapien.render.RenderMaterial(base_color=[0.1, 0.8, 0.2, 1]),
                                    pose=sapien.Pose(q=[0.7071068, 0, 0.7071068, 0]))
        builder.initial_pose = sapien.Pose(p=[0.68, 0, 5e-4])
        self.goal_region = builder.build_kinematic(name="goal_region")
        self._register_obstacles([self.board, self.upper, self.cabinet, self.back, self.beam, self.table])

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
