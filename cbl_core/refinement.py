"""Applying the refinement policy's action to theta: scaling, bounds, accumulation.

The action a in [-1, 1]^(7K) has theta's layout: K prior changes, then K x 6 pose-mean
changes (x, y, z in m, then the relative rotation vector in rad). One decision moves
- priors by a * prior_step; they are then clipped at prior_floor and renormalised;
- position means by a * position_step, and rotation means by a * rotation_step.
The changes accumulate over an episode's decisions, but no mean strays more than
position_bound / rotation_bound from the base model. theta resets to the base model at
every episode start. Covariances never change. The steps follow SAC-GMM's public
settings: mean changes of 0.01 to 0.1 of the data scale, prior changes 0 to 0.15.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .errors import CBLError
from .skill_model import SkillModel


@dataclass
class DeltaThetaConfig:
    prior_step: float = 0.1
    position_step: float = 0.03  # m per decision
    rotation_step: float = 0.05  # rad per decision
    position_bound: float = 0.06  # m from the base means, per component and axis
    rotation_bound: float = 0.2  # rad
    prior_floor: float = 0.01

    def to_dict(self) -> dict:
        return asdict(self)


class ThetaRefinement:
    """theta of one episode: the base model's, plus the accumulated, bounded changes."""

    def __init__(self, model: SkillModel, config: DeltaThetaConfig | None = None):
        self.model = model
        self.config = config or DeltaThetaConfig()
        self.base = model.theta.copy()
        self._base_priors, self._base_mu = model.split_theta(self.base)
        c = self.config
        self._mean_step = np.array([c.position_step] * 3 + [c.rotation_step] * 3)
        self._mean_bound = np.array([c.position_bound] * 3 + [c.rotation_bound] * 3)
        self.reset()

    @property
    def action_dim(self) -> int:
        return self.model.theta_dim()

    def reset(self) -> np.ndarray:
        self.theta = self.base.copy()
        return self.theta

    def apply(self, action: np.ndarray) -> np.ndarray:
        a = np.asarray(action, float).reshape(-1)
        if a.shape != (self.action_dim,):
            raise CBLError(f"delta-theta action has {a.size} entries, expected {self.action_dim}")
        if not np.isfinite(a).all():
            raise CBLError("delta-theta action holds NaN or infinite values")
        a = np.clip(a, -1.0, 1.0)
        priors, mu = self.model.split_theta(self.theta)
        d_pr, d_mu = self.model.split_theta(a)
        priors = np.maximum(priors + d_pr * self.config.prior_step, self.config.prior_floor)
        priors = priors / priors.sum()
        mu = mu + d_mu * self._mean_step
        mu = self._base_mu + np.clip(mu - self._base_mu, -self._mean_bound, self._mean_bound)
        self.theta = self.model.join_theta(priors, mu)
        return self.theta
