"""The plain-SAC baseline of Table I: SAC acting on end-effector delta poses every
control step, observing the end-effector position, x_o and x_g (paper section V-C).

Action a in [-1, 1]^6: the tool0 target moves by a[:3] * POSITION_STEP (m) and turns by
a[3:] * ROTATION_STEP (rad, a rotation vector in the base frame) per control step,
tracked through the closed-form IK. Observation (10,): tool0 position, x_o, x_g and the
fraction of the horizon left (times 0.1, the metre scale of the rest); with the episode
config's `goal_obs` (the shelf push) x_goal follows x_g (13,).
Reward per step: ManiSkill's normalised dense reward, plus `success_reward` on success and
minus `collision_penalty` on collision. The episode lasts the skill's N x nu steps, and
its end is terminal, as the skill episode's is (paper eq. 2 sums over a finite horizon):
SAC does not bootstrap past it, and the time left in s keeps the state Markov (Pardo et
al. 2018, "Time limits in reinforcement learning").
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np

from cbl_core import ur5_kinematics as kin
from cbl_core.names import noise_seed

from .envs import make_env
from .pose_controller import track_poses
from .skill_episode import EpisodeConfig, scene_dim, scene_obs, task_reset_options

POSITION_STEP = 0.01
ROTATION_STEP = 0.05
OBS_DIM, ACT_DIM = 10, 6


def obs_dim(config: EpisodeConfig) -> int:
    return OBS_DIM - scene_dim(EpisodeConfig()) + scene_dim(config)


class EEDeltaEnv(gym.Env):
    def __init__(self, task: str, config: EpisodeConfig, env=None):
        self.task, self.config = task, config
        self.env = env or make_env(task, control_mode="pd_joint_pos", obs_mode="none")
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim(config),), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32)
        self.max_steps = config.batch_steps * config.batches
        self._noise = np.random.default_rng(0)

    def _obs(self, info) -> np.ndarray:
        scene = scene_obs(info, self.config)
        if self.config.obs_noise_std > 0:
            scene = scene + self._noise.normal(0.0, self.config.obs_noise_std, size=len(scene))
        left = 0.1 * (1.0 - self.steps / self.max_steps)
        s = np.concatenate([self._pose[:3], scene, [left]]).astype(np.float64)
        return s.astype(np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self._noise = np.random.default_rng(noise_seed(seed))
        _, info = self.env.reset(seed=seed, options=task_reset_options(self.config, options))
        self._q = self.env.unwrapped.agent.robot.get_qpos()[0].cpu().numpy().astype(np.float64)
        self._pose = kin.fk(self._q)
        self.steps = 0
        return self._obs(info), {}

    def step(self, action):
        a = np.clip(np.nan_to_num(np.asarray(action, float)), -1, 1)
        R = kin.axis_angle_to_matrix(a[3:] * ROTATION_STEP) @ kin.axis_angle_to_matrix(self._pose[3:])
        target = np.concatenate([self._pose[:3] + a[:3] * POSITION_STEP, kin.matrix_to_axis_angle(R)])
        q, ok = track_poses(target[None], self._q)
        switched = False
        if ok[0]:
            switched = bool(kin.branch_of(q[0]) != kin.branch_of(self._q))
            self._q, self._pose = q[0], target
        _, r, _, _, info = self.env.step(self._q.astype(np.float32))
        self.steps += 1
        success, collision = bool(info["success"]), bool(info["collision"])
        reward = float(r) + self.config.success_reward * success - self.config.collision_penalty * collision
        terminated = success or collision or self.steps >= self.max_steps
        return self._obs(info), reward, terminated, False, {
            "success": success, "collision": collision, "violation": False,
            "collision_arm": bool(info["collision_arm"]), "branch_switches": int(switched)}

    def close(self):
        self.env.close()
