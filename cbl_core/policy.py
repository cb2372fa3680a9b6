"""The refinement policy network pi_phi(s) -> a: a tanh-squashed Gaussian MLP.

Kept in the core so the actors (which act) and the learner (which trains) share one
definition. Actors only need `act` and the state dict.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
INIT_STD = 0.1


class TanhGaussianPolicy(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256, input_scale: float = 1.0,
                 init_std: float = INIT_STD):
        super().__init__()
        self.obs_dim, self.act_dim, self.hidden = obs_dim, act_dim, hidden
        # The network sees (obs - obs_mean) * obs_scale. Buffers, not parameters: the
        # learner sets them once from its first batch (SAC.fit_obs_normalizer), and they
        # travel with the weights. Until then obs_scale is `input_scale` (metres to ~1).
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_scale", torch.full((obs_dim,), float(input_scale)))
        self.trunk = nn.Sequential(nn.Linear(obs_dim, hidden), nn.ReLU(),
                                   nn.Linear(hidden, hidden), nn.ReLU())
        self.mean = nn.Linear(hidden, act_dim)
        self.log_std = nn.Linear(hidden, act_dim)
        # Start as "change nothing, a little noise": zero mean and std about init_std. A
        # refinement policy acts cumulatively on the skill, and a random initial mean
        # drifts the whole trajectory (into the table) before learning has begun.
        nn.init.zeros_(self.mean.weight)
        nn.init.zeros_(self.mean.bias)
        nn.init.zeros_(self.log_std.weight)
        u = (np.log(init_std) - LOG_STD_MIN) / (0.5 * (LOG_STD_MAX - LOG_STD_MIN)) - 1
        nn.init.constant_(self.log_std.bias, float(np.arctanh(np.clip(u, -0.99, 0.99))))

    def forward(self, obs: torch.Tensor):
        h = self.trunk((obs - self.obs_mean) * self.obs_scale)
        log_std = torch.tanh(self.log_std(h))
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)
        return self.mean(h), log_std

    def sample(self, obs: torch.Tensor, with_pre_tanh_mean: bool = False):
        """(action in [-1, 1], log-probability, deterministic action) with reparameterisation;
        `with_pre_tanh_mean`: the mean before the tanh in place of the deterministic action."""
        mean, log_std = self(obs)
        std = log_std.exp()
        x = mean + std * torch.randn_like(mean)
        y = torch.tanh(x)
        log_prob = (-0.5 * ((x - mean) / std) ** 2 - log_std - 0.5 * np.log(2 * np.pi)).sum(-1)
        log_prob = log_prob - torch.log(1 - y * y + 1e-6).sum(-1)
        return y, log_prob, (mean if with_pre_tanh_mean else torch.tanh(mean))

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        o = torch.as_tensor(np.asarray(obs, np.float32)).reshape(1, -1)
        a, _, mean = self.sample(o)
        return (mean if deterministic else a)[0].numpy()
