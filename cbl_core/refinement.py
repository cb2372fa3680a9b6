"""Applying the refinement policy's action to theta: scaling, bounds, accumulation.

The action a in [-1, 1]^(7K) has theta's layout: K prior changes, then K x 6 pose-mean
changes (x, y, z in m, then the relative rotation vector in rad). One decision moves the
priors by a * prior_step; they are then clipped at prior_floor and renormalised. It moves
the pose means by a times a step per component and axis:
- `mean_scale="spread"` (the default): the step is spread_step times the demonstrations'
  spread there, the standard deviation of that pose axis given time in that component
  (SkillModel.pose_spread). A unit of action then means as much everywhere: the x mean of
  a push moves by centimetres, where the demonstrations varied with the IC, and its z mean
  by millimetres, where they did not (a pusher 1 cm lower hits the table). This is
  SAC-GMM's "mean changes scaled to the data" taken per axis.
- `mean_scale="fixed"`: position_step and rotation_step for every component and axis
  (position_step_z, where given, for z).
The changes accumulate over an episode's decisions, but no mean strays more than its bound
from the base model. theta resets to the base model at every episode start. Covariances
never change. docs/notebook/2026-12-13-skill-refinement-what-held-it-back.md measures the
two scales against each other.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .errors import CBLError
from .skill_model import SkillModel

# s begins with [x_o, x_g] (tool to obstacle, tool to target, 3 + 3): the scene part of the
# refinement policy's observation, whatever the episode appends after it.
SCENE_OBS_DIM = 6


@dataclass
class DeltaThetaConfig:
    prior_step: float = 0.1
    position_step: float = 0.03  # m per decision
    # m per decision on the z means with the "fixed" scale; None: position_step. A push
    # runs its paddle about 1 cm over the table: a step of several centimetres in height
    # puts every explored push into the table or over the cube (docs/results.md).
    position_step_z: float | None = None
    rotation_step: float = 0.05  # rad per decision
    position_bound: float = 0.06  # m from the base means, per component and axis
    rotation_bound: float = 0.2  # rad
    prior_floor: float = 0.01
    # "fixed": the steps and bounds above, alike for every component and axis. "spread":
    # each component's and axis's step is spread_step times the demonstrations' spread
    # there (SkillModel.pose_spread, at least spread_floor_position / _rotation), and its
    # bound spread_bound times that; the priors keep prior_step.
    mean_scale: str = "spread"
    spread_step: float = 3.0
    spread_bound: float = 3.0
    spread_floor_position: float = 0.003  # m
    spread_floor_rotation: float = 0.01  # rad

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
        if c.mean_scale == "fixed":
            z_step = c.position_step if c.position_step_z is None else c.position_step_z
            self._mean_step = np.array([c.position_step] * 2 + [z_step] + [c.rotation_step] * 3)
            self._mean_bound = np.array([c.position_bound] * 3 + [c.rotation_bound] * 3)
        elif c.mean_scale == "spread":
            floor = np.array([c.spread_floor_position] * 3 + [c.spread_floor_rotation] * 3)
            spread = np.maximum(model.pose_spread(), floor)
            self._mean_step, self._mean_bound = c.spread_step * spread, c.spread_bound * spread
        else:
            raise CBLError(f"mean_scale must be 'fixed' or 'spread', got {c.mean_scale!r}")
        self.reset()

    @property
    def mean_step(self) -> np.ndarray:
        """How far one unit of action moves each pose mean: (6,) for "fixed", (K, 6) for "spread"."""
        return self._mean_step

    @property
    def mean_bound(self) -> np.ndarray:
        """How far each pose mean may stray from the base model's, shaped as `mean_step`."""
        return self._mean_bound

    @property
    def action_dim(self) -> int:
        return self.model.theta_dim()

    def reset(self) -> np.ndarray:
        self.theta = self.base.copy()
        return self.theta

    def progress(self) -> np.ndarray:
        """The accumulated change in theta's layout, in decisions' worth for the priors and
        as a fraction of the bound for the means."""
        priors, mu = self.model.split_theta(self.theta)
        return self.model.join_theta((priors - self._base_priors) / self.config.prior_step,
                                     (mu - self._base_mu) / self._mean_bound)

    def apply(self, action: np.ndarray) -> np.ndarray:
        """theta <- what `action` makes of it (`preview`); returns the new theta."""
        self.theta = self.preview(action)
        return self.theta

    def preview(self, action: np.ndarray) -> np.ndarray:
        """The theta `action` would give, from the current one, which stays as it is."""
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
        return self.model.join_theta(priors, mu)
