"""What the three CBL tasks share: the UR5 on a table, box obstacles, collision evaluation,
the x_o / x_g observations, initial-condition sampling and the render camera.

World frame = the UR5's base frame (the robot stands at the origin on the table top, z=0),
so every pose the tasks report is directly a pose the UR controller understands.

Collision (documented threshold): a robot link other than `base_link` touching an
obstacle (table, wall, cabinet body) with a contact impulse above
`collision_impulse_threshold` (N·s, summed over the contact points of that pair, read
after the last physics sub-step of a control step). It latches for the episode.

Observations (paper eq. 1), added to ManiSkill's state observation as `extra` keys:
- `x_o`: vector from the TCP (pusher tip) to the closest point of the task's obstacle
  (the wall for pushing, the cabinet body's bounding box for the drawer; the table is
  not the obstacle, its height is in `tool0_pose`),
- `x_g`: vector from the TCP to the target (the cube, or the drawer handle),
both with optional Gaussian noise of standard deviation `obs_noise_std` metres.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import sapien
import torch

from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.structs.types import SimConfig

from cbl_core.names import noise_seed
from cbl_core.ur5_model import TOOL_LINK

from ..pose_controller import CONTROL_FREQ
from ..sapien_handles import physx_bodies
from ..ur5_agent import UR5Pusher

# Table top (z = 0) under the robot and the workspace in front of it (+x).
TABLE_HALF = (0.6, 0.6, 0.02)
TABLE_CENTRE = (0.35, 0.0, -0.02)
# Joint noise of the robot start around the rest configuration (rad, uniform). Small: the
# refinement policy sees the target only relative to the TCP (x_g), so a widely varying
# start would hide where the target is.
ROBOT_START_NOISE = 0.01


def box_closest_point(p: torch.Tensor, centre: torch.Tensor, rot: torch.Tensor,
                      half: torch.Tensor) -> torch.Tensor:
    """Closest point of an oriented box to points p (B,3); rot (B,3,3) box->world."""
    local = torch.einsum("bji,bj->bi", rot, p - centre)
    clamped = torch.maximum(torch.minimum(local, half), -half)
    return centre + torch.einsum("bij,bj->bi", rot, clamped)


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """wxyz quaternions (B,4) -> rotation matrices (B,3,3)."""
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1).reshape(-1, 3, 3)


def quat_to_axis_angle(q: torch.Tensor) -> torch.Tensor:
    """wxyz quaternions (B,4) -> rotation vectors (B,3), angle in [0, pi]."""
    q = torch.where(q[:, :1] < 0, -q, q)
    v = q[:, 1:]
    s = torch.linalg.norm(v, dim=-1, keepdim=True)
    angle = 2 * torch.atan2(s, q[:, :1])
    scale = torch.where(s > 1e-8, angle / s.clamp_min(1e-12), 2.0 / q[:, :1].clamp_min(1e-12))
    return v * scale


def yaw_quat(yaw: torch.Tensor) -> torch.Tensor:
    """Rotations about z (B,) -> wxyz quaternions (B,4)."""
    zero = torch.zeros_like(yaw)
    return torch.stack([torch.cos(yaw / 2), zero, zero, torch.sin(yaw / 2)], -1)


class CBLTaskEnv(BaseEnv):
    """Base class: subclasses add their objects, ICs, success and target."""

    SUPPORTED_ROBOTS = ["ur5_pusher"]
    agent: UR5Pusher
    collision_impulse_threshold = 1e-3  # N·s; 0.1 N sustained over a 10 ms sub-step
    # How far training's ICs reach past the task's ranges (skill_episode.EpisodeConfig's
    # `training_ics`), per entry of the task's sampled IC; None: training uses the ranges.
    training_margin = None
    # The start configuration; None: the UR5 agent's rest keyframe (a task whose scene
    # leaves no room for that posture gives its own).
    rest_qpos = None
    # IC entries every demonstration fixes (the rest drawn by its seed); empty: the whole
    # IC drawn. A task whose ICs vary what the skill must do (the shelf push's direction
    # and length) demonstrates its nominal case, and the refinement adapts it.
    demonstration_ic: dict = {}
    # K, the skill model's mixture components (actors.skills): enough that GMR keeps the
    # demonstrated trajectory within about 5 mm (mean), and that delta theta on the means
    # can reshape it for every IC of the task's ranges.
    skill_components = 5
    # Render camera looking at the workspace from the front-left, above the table.
    render_eye = (0.75, 1.15, 0.85)
    render_target = (0.3, -0.05, 0.12)

    def __init__(self, *args, robot_uids="ur5_pusher", obs_noise_std: float = 0.0,
                 robot_start_noise: float = ROBOT_START_NOISE, **kwargs):
        if not np.isfinite(obs_noise_std) or obs_noise_std < 0:
            raise ValueError(f"obs_noise_std must be a finite number >= 0, got {obs_noise_std}")
        self.obs_noise_std = float(obs_noise_std)
        self.robot_start_noise = float(robot_start_noise)
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    # ----------------------------------------------------------------- configuration
    @property
    def _default_sim_config(self):
        return SimConfig(sim_freq=100, control_freq=CONTROL_FREQ)

    @property
    def _default_sensor_configs(self):
        return []

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at(list(self.render_eye), list(self.render_target))
        return CameraConfig("render_camera", pose=pose, width=512, height=512, fov=1.0,
                            near=0.01, far=100)

    def _load_agent(self, options: dict):
        super()._load_agent(options, sapien.Pose(p=[0, 0, 0]))

    # ----------------------------------------------------------------- scene helpers
    def _build_box(self, name, half, colour, pose=None, body_type="static", collision=True):
        builder = self.scene.create_actor_builder()
        if collision:
            builder.add_box_collision(half_size=list(half))
        builder.add_box_visual(half_size=list(half),
                               material=sapien.render.RenderMaterial(base_color=list(colour)))
        builder.initial_pose = pose or sapien.Pose()
        return {"static": builder.build_static, "kinematic": builder.build_kinematic,
                "dynamic": builder.build}[body_type](name=name)

    def _load_table(self):
        self.table = self._build_box("table", TABLE_HALF, (0.72, 0.6, 0.45, 1),
                                     sapien.Pose(p=list(TABLE_CENTRE)))
        # A floor far below, for looks only.
        self._build_box("floor", (3, 3, 0.01), (0.3, 0.3, 0.32, 1),
                        sapien.Pose(p=[0, 0, -0.8]), collision=False)

    def _register_obstacles(self, bodies: list) -> None:
        """Actors/links whose contact with the robot counts as a collision."""
        self._obstacle_bodies = bodies
        robot_links = [l for l in self.agent.robot.get_links() if l.name != "base_link"]
        self._robot_links = robot_links
        self._robot_components = {b for l in robot_links for b in physx_bodies(l)}
        self._arm_components = {b for l in robot_links if l.name != TOOL_LINK for b in physx_bodies(l)}
        self._obstacle_components = {b for o in bodies for b in physx_bodies(o)}

    # ----------------------------------------------------------------- episodes
    def _uniform(self, env_idx, low, high, options: dict | None = None) -> torch.Tensor:
        """Seeded uniform samples (len(env_idx), len(low)) from ManiSkill's episode RNG;
        with `options` asking for `training_ics`, over [low, high] widened by the task's
        `training_margin` (the same length as low) at both ends."""
        low, high = np.asarray(low, float), np.asarray(high, float)
        if self.training_margin is not None and (options or {}).get("training_ics"):
            margin = np.asarray(self.training_margin, float)
            low, high = low - margin, high + margin
        rng = self._batched_episode_rng[env_idx]
        return torch.as_tensor(rng.uniform(low=low, high=high, size=(len(low),)),
                               dtype=torch.float32, device=self.device)

    def _initialize_robot(self, env_idx, options: dict):
        b = len(env_idx)
        ic = (options or {}).get("initial_condition", {})
        rest = torch.as_tensor(self.agent.keyframes["rest"].qpos if self.rest_qpos is None else self.rest_qpos,
                               dtype=torch.float32, device=self.device)
        if "robot_qpos" in ic:
            qpos = torch.as_tensor(np.asarray(ic["robot_qpos"], float), dtype=torch.float32,
                                   device=self.device).reshape(-1, 6).expand(b, 6)
        else:
            n = self.robot_start_noise
            qpos = rest + self._uniform(env_idx, [-n] * 6, [n] * 6)
        self.agent.reset(qpos)
        # `robot_base` (x, y, z): where the robot's base stands in the scene, the origin unless
        # given. The hardware bridge's twin puts it off the nominal place, and its mirror where
        # perception saw it; every other entry and reading stays in the scene's frame.
        base = np.asarray(ic.get("robot_base", (0.0, 0.0, 0.0)), float).reshape(3)
        if not np.all(np.isfinite(base)):
            raise ValueError(f"initial condition 'robot_base' is not finite: {ic['robot_base']}")
        self.agent.robot.set_pose(sapien.Pose(p=base.tolist()))
        if not hasattr(self, "_collided"):
            self._collided, self._collided_arm = (
                torch.zeros(self.num_envs, dtype=torch.bool, device=self.device) for _ in range(2))
        self._collided[env_idx] = False
        self._collided_arm[env_idx] = False
        self._box_cache = None  # obstacles may move between episodes
        # Observation noise reproducible from the episode seed (of the first env reset).
        self._noise_rng = torch.Generator(device=self.device)
        self._noise_rng.manual_seed(noise_seed(int(self._episode_seed[int(env_idx[0])])))

    @staticmethod
    def _ic_value(ic: dict, key: str, sampled: torch.Tensor) -> torch.Tensor:
        """An initial-condition entry given explicitly in options, else the sampled one."""
        if key not in ic:
            return sampled
        v = torch.as_tensor(np.asarray(ic[key], float), dtype=sampled.dtype, device=sampled.device)
        if not torch.isfinite(v).all():
            raise ValueError(f"initial condition {key!r} is not finite: {ic[key]}")
        return v.reshape(-1, sampled.shape[-1]).expand_as(sampled).clone()

    # ----------------------------------------------------------------- evaluation
    def robot_obstacle_impulse(self, arm_only: bool = False) -> torch.Tensor:
        """Largest robot-obstacle pair impulse magnitude (N·s) per env, this control step;
        with `arm_only`, over the arm's links only (the tool, TOOL_LINK, left out)."""
        robot = self._arm_components if arm_only else self._robot_components
        if not self.scene.gpu_sim_enabled:
            # One pass over PhysX's contact list: much cheaper on CPU than a query per pair.
            totals: dict = {}
            for c in self.scene.px.get_contacts():
                b0, b1 = c.bodies
                if b0 in robot and b1 in self._obstacle_components:
                    key = (b0, b1)
                elif b1 in robot and b0 in self._obstacle_components:
                    key = (b1, b0)
                else:
                    continue
                imp = sum((np.asarray(p.impulse) for p in c.points), np.zeros(3))
                totals[key] = totals.get(key, np.zeros(3)) + imp
            worst = max((float(np.linalg.norm(v)) for v in totals.values()), default=0.0)
            return torch.tensor([worst], device=self.device)
        worst = torch.zeros(self.num_envs, device=self.device)
        for link in self._robot_links:
            if arm_only and link.name == TOOL_LINK:
                continue
            for obstacle in self._obstacle_bodies:
                imp = self.scene.get_pairwise_contact_impulses(link, obstacle)
                worst = torch.maximum(worst, torch.linalg.norm(imp, dim=-1))
        return worst

    def _collision_now(self) -> torch.Tensor:
        return self.robot_obstacle_impulse() > self.collision_impulse_threshold

    def step_servo_action(self, action) -> torch.Tensor:
        """One period of the controller and the physics, without `BaseEnv.step`'s evaluation,
        observation and reward (`cbl ursim`'s twin at the servo rate, bridge.twin); this
        step's latched arm-obstacle contact."""
        self._step_action(action)
        self._elapsed_steps += 1
        return self.latch_collision()

    def latch_collision(self) -> torch.Tensor:
        """This step's arm-obstacle contact, latched into the episode's collision flag. Right
        after a reset PhysX still lists the previous episode's last contacts: only contacts
        from a step of this episode count. Idempotent within a step (evaluate calls it, and
        `cbl ursim`'s twin calls it alone at the servo rate: bridge.twin.TwinWorld.step_servo)."""
        collision_now = self._collision_now() & (self.elapsed_steps > 0)
        if bool(collision_now.any()):  # which part touched: asked only when something did
            arm_now = (self.robot_obstacle_impulse(arm_only=True) > self.collision_impulse_threshold) & collision_now
            self._collided_arm = self._collided_arm | arm_now
        self._collided = self._collided | collision_now
        return collision_now

    def evaluate(self) -> dict:
        # Everything the observation and the reward need is computed here once per step
        # (ManiSkill calls evaluate, then get_obs and get_reward with this info).
        collision_now = self.latch_collision()
        tcp = self.agent.tcp.pose.p
        success = self._task_success() & ~self._collided
        return {"success": success, "collision": self._collided.clone(),
                "collision_now": collision_now, "fail": self._collided.clone(),
                # the collision split by part: an arm link (not the tool) touched, or only the tool
                "collision_arm": self._collided_arm.clone(), "collision_tool": self._collided & ~self._collided_arm,
                "x_o": self._x_o_from(tcp), "x_g": self._target_position() - tcp,
                **self._task_info()}

    # ----------------------------------------------------------------- observations
    def tool0_pose_base(self) -> torch.Tensor:
        """tool0 pose [x, y, z, rx, ry, rz] in the UR base frame (= world frame here)."""
        raw = self.agent.flange.pose.raw_pose
        return torch.cat([raw[:, :3], quat_to_axis_angle(raw[:, 3:])], -1)

    def _noisy(self, v: torch.Tensor) -> torch.Tensor:
        if self.obs_noise_std <= 0:
            return v
        noise = torch.randn(v.shape, generator=self._noise_rng, device=v.device, dtype=v.dtype)
        return v + noise * self.obs_noise_std

    def _obstacle_box_tensors(self) -> list:
        """[(centre, rot, half)] of the obstacle boxes, cached until the next episode."""
        if getattr(self, "_box_cache", None) is None:
            self._box_cache = []
            for actor, half in self._obstacle_boxes():
                pose = actor.pose
                self._box_cache.append((pose.p.clone(), quat_to_matrix(pose.q),
                                        torch.as_tensor(half, dtype=torch.float32, device=self.device)))
        return self._box_cache

    def _x_o_from(self, tcp: torch.Tensor) -> torch.Tensor:
        best, best_d = None, None
        for centre, rot, half in self._obstacle_box_tensors():
            v = box_closest_point(tcp, centre, rot, half) - tcp
            d = torch.linalg.norm(v, dim=-1)
            if best is None:
                best, best_d = v, d
            else:
                closer = d < best_d
                best = torch.where(closer[:, None], v, best)
                best_d = torch.minimum(d, best_d)
        return best

    def x_o(self) -> torch.Tensor:
        """TCP to the closest point of the obstacle (noise-free)."""
        return self._x_o_from(self.agent.tcp.pose.p)

    def x_g(self) -> torch.Tensor:
        """TCP to the target (noise-free)."""
        return self._target_position() - self.agent.tcp.pose.p

    def _get_obs_extra(self, info: dict):
        x_o = info["x_o"] if "x_o" in info else self.x_o()
        x_g = info["x_g"] if "x_g" in info else self.x_g()
        obs = dict(tcp_pose=self.agent.tcp.pose.raw_pose, tool0_pose=self.tool0_pose_base(),
                   x_o=self._noisy(x_o), x_g=self._noisy(x_g))
        obs.update(self._task_obs(info))
        return obs

    # ----------------------------------------------------------------- rewards
    def compute_dense_reward(self, obs: Any, action, info: dict):
        """Approach the target, then the task's own progress; success 10, collision -5."""
        reach = 1 - torch.tanh(5 * torch.linalg.norm(info["x_g"], dim=-1))
        r = reach + 2 * self._task_progress(info)
        r = torch.where(info["success"], torch.full_like(r, 10.0), r)
        return torch.where(info["collision"], r - 5.0, r)

    def compute_normalized_dense_reward(self, obs: Any, action, info: dict):
        return self.compute_dense_reward(obs, action, info) / 10.0

    # ----------------------------------------------------------------- per task
    def _obstacle_boxes(self) -> list:
        """[(actor_or_link, half_size)] boxes whose closest point defines x_o."""
        raise NotImplementedError

    def _target_position(self) -> torch.Tensor:
        raise NotImplementedError

    def ic_obstacles(self) -> list:
        """Obstacles that move between ICs, as `cbl_core.ur5_collision.Box`es in the base
        frame where this IC put them (the first env). The static ones (table, wall) are in
        the task's HAP task space; none move in the pushing tasks."""
        return []

    def _task_success(self) -> torch.Tensor:
        raise NotImplementedError

    def _task_info(self) -> dict:
        return {}

    def _task_obs(self, info: dict) -> dict:
        return {}

    def _task_progress(self, info: dict) -> torch.Tensor:
        """In [0, 1]: how far the task is done (for the dense reward)."""
        raise NotImplementedError
