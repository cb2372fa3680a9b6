"""A hand-written refinement: the labelled reference row beside the learned ones.

It is never the method (every policy in Table I is learned); it shows what the paper's
delta-theta space can do, so a learner that does worse than it is known to be broken.

Rule, for a task whose goal lies a fixed offset from its target (the drawer, the paper's
two pushes): the target x_g (TCP to target) seen at the first decision, minus its mean over
training ICs, is the IC's offset from the ICs the demonstrations average over. Every
component's x and y pose means move by that offset, as far as each decision's step allows;
later decisions move the remainder. Nothing else changes.

Rule, for a task whose goal moves apart from its target (`goal_obs`: the shelf push), whose
demonstrations show one nominal IC (`demonstration_ic`): the skill's trajectory is carried
into the IC's push frame. Against the demonstrated IC's s, the target's offset moves it,
the direction of x_goal (target to goal) turns it about the target, tool orientation
included, and x_goal's length stretches the part from the contact on along the push. The
approach eases into that from the start pose, which does not move. The pose means whose GMR
comes nearest the carried trajectory (`SkillModel.fit_means`, the priors unchanged) are the
decisions' aim, reached as fast as each decision's step allows.
"""
from __future__ import annotations

import numpy as np

from cbl_core import ur5_kinematics as kin
from cbl_core.ur5_model import TCP_OFFSET

from .demonstrator import rot_z
from .envs import train_ic_seed

REFERENCE_ICS = 50  # training ICs whose mean x_g is the "no offset" point
# The push frame's stretch starts this far behind the target's centre along the push (the
# paddle's contact: the cube's half side and the paddle's radius, about 3 cm), and the
# approach has moved into the frame by this phase (the descent's start).
CONTACT_BEHIND = 0.03
EASE_PHASE = 0.25


class HandWrittenRefinement:
    def __init__(self, env, seed: int = 0, ics: int = REFERENCE_ICS):
        self.env = env
        self._aim = None
        self._offset = None
        self.push_frame = bool(env.config.goal_obs and env.env.unwrapped.demonstration_ic)
        if self.push_frame:
            obs, _ = env.reset(seed=train_ic_seed(seed, 0),
                               options={"initial_condition": dict(env.env.unwrapped.demonstration_ic)})
            self.demo_x_g, self.demo_x_goal = np.asarray(obs[3:6], float), np.asarray(obs[6:9], float)
        else:
            x_g = [env.reset(seed=train_ic_seed(seed, i))[0][3:6] for i in range(ics)]
            self.mean_x_g = np.mean(x_g, 0)

    def act(self, obs: np.ndarray) -> np.ndarray:
        env = self.env
        ref = env.refinement
        priors, mu = env.model.split_theta(ref.theta)
        _, base_mu = env.model.split_theta(ref.base)
        if env.batch == 0:
            if self.push_frame:
                self._aim = self._push_frame_means(np.asarray(obs, float))
            else:
                self._offset = np.asarray(obs[3:5], float) - self.mean_x_g[:2]
        want = np.zeros_like(mu)
        if self.push_frame:
            want = self._aim - mu
        else:
            want[:, :2] = self._offset - (mu - base_mu)[:, :2]
        step = np.broadcast_to(ref.mean_step, mu.shape)
        a_mu = np.clip(want / step, -1.0, 1.0)
        return env.model.join_theta(np.zeros_like(priors), a_mu).astype(np.float32)

    def _push_frame_means(self, obs: np.ndarray) -> np.ndarray:
        env, model = self.env, self.env.model
        ref = env.refinement
        phase = np.linspace(0.0, 1.0, env.config.batch_steps * env.config.batches)
        poses = model.to_poses(model.regress(phase))
        R = kin.axis_angle_to_matrix(poses[:, 3:])
        # where the demonstrated target lay, seen from the skill's start (its TCP at phase 0)
        target0 = poses[0, :3] + R[0] @ TCP_OFFSET + self.demo_x_g
        g0, g = self.demo_x_goal[:2], obs[6:8]
        turn = float(np.arctan2(g[1], g[0]) - np.arctan2(g0[1], g0[0]))
        stretch = float(np.linalg.norm(g) / max(np.linalg.norm(g0), 1e-6))
        u0 = g0 / max(np.linalg.norm(g0), 1e-6)
        shift = obs[3:5] - self.demo_x_g[:2]
        d = poses[:, :2] - target0[:2]
        along = d @ u0
        perp = d - along[:, None] * u0
        along = np.where(along > -CONTACT_BEHIND, -CONTACT_BEHIND + (along + CONTACT_BEHIND) * stretch, along)
        Rz = rot_z(turn)
        carried_xy = target0[:2] + shift + (along[:, None] * u0 + perp) @ Rz[:2, :2].T
        w = np.clip(phase / EASE_PHASE, 0.0, 1.0)[:, None]
        xy = poses[:, :2] + w * (carried_xy - poses[:, :2])
        turned = kin.matrix_to_axis_angle(np.stack([rot_z(turn * wi) for wi in w[:, 0]]) @ R)
        carried = np.concatenate([xy, poses[:, 2:3], turned], 1)
        aim = model.fit_means(phase, model.from_poses(carried), model.split_theta(ref.theta)[0])
        _, base_mu = model.split_theta(ref.base)
        bound = np.broadcast_to(ref.mean_bound, aim.shape)
        return base_mu + np.clip(aim - base_mu, -bound, bound)
