"""A hand-written refinement: the labelled reference row beside the learned ones.

It is never the method (every policy in Table I is learned); it shows what the paper's
delta-theta space can do, so a learner that does worse than it is known to be broken.

Rule: the target x_g (TCP to target) seen at the first decision, minus its mean over
training ICs, is the IC's offset from the ICs the demonstrations average over. Every
component's x and y pose means move by that offset, as far as each decision's step allows;
later decisions move the remainder. Nothing else changes.
"""
from __future__ import annotations

import numpy as np

from .envs import train_ic_seed

REFERENCE_ICS = 50  # training ICs whose mean x_g is the "no offset" point


class HandWrittenRefinement:
    def __init__(self, env, seed: int = 0, ics: int = REFERENCE_ICS):
        x_g = [env.reset(seed=train_ic_seed(seed, i))[0][3:6] for i in range(ics)]
        self.mean_x_g = np.mean(x_g, 0)
        self.env = env
        self._offset = None

    def act(self, obs: np.ndarray) -> np.ndarray:
        env = self.env
        ref = env.refinement
        if env.batch == 0:
            self._offset = np.asarray(obs[3:5], float) - self.mean_x_g[:2]
        priors, mu = env.model.split_theta(ref.theta)
        _, base_mu = env.model.split_theta(ref.base)
        want = np.zeros_like(mu)
        want[:, :2] = self._offset - (mu - base_mu)[:, :2]
        step = np.broadcast_to(ref.mean_step, mu.shape)
        a_mu = np.clip(want / step, -1.0, 1.0)
        return env.model.join_theta(np.zeros_like(priors), a_mu).astype(np.float32)
