"""Soft actor-critic in plain torch, readable top to bottom (CleanRL style).

Tanh-Gaussian actor (cbl_core.policy), an ensemble of Q networks (twin by default,
optionally with LayerNorm) with Polyak-averaged targets, and an entropy temperature tuned
automatically towards a target entropy of -|A|.
Hyper-parameters and their sources are in `SACConfig`.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from cbl_core.policy import TanhGaussianPolicy


@dataclass
class SACConfig:
    """Defaults: Haarnoja et al. 2018 and SAC-GMM's public settings (docs/skill-refinement.md)."""
    lr: float = 3e-4  # critic and temperature (Adam)
    actor_lr: float | None = None  # None: lr
    policy_delay: int = 1  # critic updates per actor update (TD3's trick when > 1)
    batch_size: int = 256
    gamma: float = 0.99
    tau: float = 0.005  # Polyak factor of the target critics
    hidden: int = 256  # two hidden layers of this width, actor and critics
    init_alpha: float = 0.1  # starting entropy temperature
    init_std: float = 0.1  # the actor's starting std (pre-tanh), around a zero mean
    target_entropy: float | None = None  # None: -|A|
    replay_capacity: int = 100_000  # SAC-GMM used 1e4..3e5
    learning_starts: int = 256  # transitions before the first update
    updates_per_transition: float = 1.0
    # The rate limiter's slack on the insert side (Reverb's error buffer): actors wait before
    # a new episode while the learner owes more updates than this. Every episode then acts
    # on weights trained about as long as in the one-process loop, however many actors
    # there are and however short their episodes: without it, 2 actors on the shelf push ran
    # 1000 episodes on weights trained 40% less than one process's (docs/results.md).
    max_updates_owed: int = 64
    input_scale: float = 10.0  # observations are metres (~0.1): scaled to ~1 for the networks
    # Standardise observations: from the first update on, the networks see
    # (obs - mean) / max(std, obs_std_floor) with the mean and std of that first batch,
    # then fixed (a fixed normaliser keeps old transitions' inputs unchanged). Without it
    # the IC's part of x_g (a few cm) rides on its mean (tens of cm) and the refinement
    # policy came to ignore s: one delta theta for every IC.
    normalize_obs: bool = False
    obs_std_floor: float = 0.01
    # Standardise only the first this many observation entries (None: all); the rest keep
    # the fixed input_scale. For entries whose range is known beforehand: the episode's
    # progress in s (EpisodeConfig.progress_obs) is tiny in the first batch, when the
    # normaliser is fitted, and grows as the policy learns.
    standardize_dims: int | None = None
    # L2 penalty on the actor's pre-tanh mean, as the original SAC implementation had (1e-3
    # on mean and log-std). Where tanh saturates, Q's gradient vanishes and nothing else
    # pulls a saturated refinement back.
    mean_reg: float = 0.0
    # The same L2 pull on the actor's mean action, tanh(mean): near zero it adds to
    # mean_reg, but its gradient fades where tanh saturates, as Q's does, so it does not
    # outweigh Q where an IC needs a large delta theta.
    action_mean_reg: float = 0.0
    # LayerNorm after each hidden layer of the critics (RLPD, Ball et al. 2023): it bounds
    # Q's extrapolation to actions the replay never saw. Off by default, on for SAC-GMM.
    critic_layer_norm: bool = False
    # Critic ensemble (REDQ, Chen et al. 2021; RLPD): n_critics Q networks; each Bellman
    # target takes the minimum over a random critic_subset of the target critics, and the
    # actor maximises the ensemble's mean. 2 and 2 are SAC's twin critics.
    n_critics: int = 2
    critic_subset: int = 2
    # The actor's learning rate falls linearly over the run's budget to this fraction of
    # actor_lr (1.0: constant). The run loop reports the budget's progress (set_progress).
    actor_lr_final_fraction: float = 1.0

    def to_dict(self) -> dict:
        return asdict(self)


class EnsembleLinear(nn.Module):
    """`n` independent linear layers applied at once to inputs of shape (n, batch, in)."""

    def __init__(self, n: int, n_in: int, n_out: int):
        super().__init__()
        bound = 1.0 / np.sqrt(n_in)  # nn.Linear's default initialisation, per member
        self.weight = nn.Parameter(torch.empty(n, n_in, n_out).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(n, 1, n_out).uniform_(-bound, bound))

    def forward(self, x):
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleLayerNorm(nn.Module):
    """LayerNorm over the features, with each member's own gain and offset."""

    def __init__(self, n: int, width: int):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(n, 1, width))
        self.bias = nn.Parameter(torch.zeros(n, 1, width))

    def forward(self, x):
        # addcmul: the gain and offset in one pass over the activations, not two
        return torch.addcmul(self.bias, F.layer_norm(x, x.shape[-1:]), self.weight)


class CriticEnsemble(nn.Module):
    """`n` Q networks Q_i(s, a), 2 hidden layers each, evaluated as one batched network
    (n = 2 is SAC's twin critics; REDQ and RLPD use 10): forward returns (n, batch)."""

    def __init__(self, n: int, obs_dim: int, act_dim: int, hidden: int, input_scale: float = 1.0,
                 layer_norm: bool = False):
        super().__init__()
        self.n = n
        self.register_buffer("obs_mean", torch.zeros(obs_dim))  # as the policy's (cbl_core.policy)
        self.register_buffer("obs_scale", torch.full((obs_dim,), float(input_scale)))
        def block(n_in):
            return [EnsembleLinear(n, n_in, hidden)] + ([EnsembleLayerNorm(n, hidden)] if layer_norm else []) + [nn.ReLU()]
        self.net = nn.Sequential(*block(obs_dim + act_dim), *block(hidden), EnsembleLinear(n, hidden, 1))

    def forward(self, obs, act):
        x = torch.cat([(obs - self.obs_mean) * self.obs_scale, act], -1)
        return self.net(x.unsqueeze(0).expand(self.n, *x.shape)).squeeze(-1)


class SAC:
    def __init__(self, obs_dim: int, act_dim: int, config: SACConfig | None = None,
                 device: str | None = None, seed: int = 0):
        self.config = c = config or SACConfig()
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        torch.manual_seed(seed)
        self.actor = TanhGaussianPolicy(obs_dim, act_dim, c.hidden, c.input_scale, c.init_std).to(self.device)
        if not 1 <= c.critic_subset <= c.n_critics:
            raise ValueError(f"critic_subset must be in [1, n_critics], got {c.critic_subset} of {c.n_critics}")
        def critic():
            return CriticEnsemble(c.n_critics, obs_dim, act_dim, c.hidden, c.input_scale,
                                  c.critic_layer_norm).to(self.device)
        self.critic, self.critic_target = critic(), critic()
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.log_alpha = torch.tensor(np.log(c.init_alpha), device=self.device, requires_grad=True)
        self.target_entropy = -float(act_dim) if c.target_entropy is None else c.target_entropy
        # fused: one kernel per step for all of a network's tensors instead of several per
        # tensor (torch's default off CUDA); on a CPU learner the optimiser is a measured
        # part of the update's cost (cbl bench pipeline).
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=c.actor_lr or c.lr, fused=True)
        self.q_opt = torch.optim.Adam(self.critic.parameters(), lr=c.lr, fused=True)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=c.lr)
        self._critic_params = list(self.critic.parameters())
        self._target_params = list(self.critic_target.parameters())
        self.updates = 0
        self.normalizer_fitted = False  # loaded networks bring their own normaliser

    def set_progress(self, fraction: float) -> None:
        """The share of the run's budget spent, in [0, 1]: sets the actor's learning rate."""
        c = self.config
        f = min(max(float(fraction), 0.0), 1.0)
        lr = (c.actor_lr or c.lr) * (1.0 - f * (1.0 - c.actor_lr_final_fraction))
        for g in self.actor_opt.param_groups:
            g["lr"] = lr

    @property
    def alpha(self) -> float:
        return float(self.log_alpha.detach().exp())

    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        return self.actor.act(obs, deterministic)

    def update(self, batch: dict) -> dict:
        c = self.config
        t = {k: torch.as_tensor(v, device=self.device) for k, v in batch.items()}
        obs, act, rew, nxt, done = t["obs"], t["actions"], t["rewards"], t["next_obs"], t["dones"]
        if c.normalize_obs and not self.normalizer_fitted:
            self.fit_obs_normalizer(obs)
        alpha = self.log_alpha.exp().detach()

        # Critics: soft Bellman target from the minimum over a random subset of the target
        # critics (both of SAC's twins when n_critics = critic_subset = 2).
        with torch.no_grad():
            a2, logp2, _ = self.actor.sample(nxt)
            q_next = self.critic_target(nxt, a2)
            if c.critic_subset < c.n_critics:
                q_next = q_next[torch.randperm(c.n_critics, device=self.device)[:c.critic_subset]]
            q_next = q_next.min(0).values - alpha * logp2
            target = rew + c.gamma * (1 - done) * q_next
        q_loss = F.mse_loss(self.critic(obs, act), target.expand(c.n_critics, -1)) * c.n_critics
        self.q_opt.zero_grad()
        q_loss.backward()
        self.q_opt.step()

        self.updates += 1
        if self.updates % c.policy_delay:
            self._soft_update()
            return {"q_loss": float(q_loss.detach()), "alpha": self.alpha}

        # Actor: maximise Q minus the entropy cost (twin critics: their minimum, as SAC;
        # an ensemble: its mean, as REDQ).
        # The critics' weights are held fixed here: the actor's loss needs Q's gradient in
        # the action only, and skipping the critics' weight gradients saves a third of
        # their backward pass.
        a, logp, pre_tanh_mean = self.actor.sample(obs, with_pre_tanh_mean=True)
        for p in self._critic_params:
            p.requires_grad_(False)
        q_all = self.critic(obs, a)
        for p in self._critic_params:
            p.requires_grad_(True)
        q_pi = q_all.min(0).values if c.n_critics == 2 else q_all.mean(0)
        actor_loss = (alpha * logp - q_pi).mean()
        if c.mean_reg:
            actor_loss = actor_loss + 0.5 * c.mean_reg * pre_tanh_mean.pow(2).sum(-1).mean()
        if c.action_mean_reg:
            actor_loss = actor_loss + 0.5 * c.action_mean_reg * torch.tanh(pre_tanh_mean).pow(2).sum(-1).mean()
        self.actor_opt.zero_grad()
        actor_loss.backward()
        self.actor_opt.step()

        # Temperature: towards the target entropy.
        alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        self.alpha_opt.zero_grad()
        alpha_loss.backward()
        self.alpha_opt.step()

        self._soft_update()
        return {"q_loss": float(q_loss.detach()), "actor_loss": float(actor_loss.detach()), "alpha": self.alpha,
                "entropy": float(-logp.detach().mean())}

    @torch.no_grad()
    def fit_obs_normalizer(self, obs: torch.Tensor) -> None:
        """Set every network's input normaliser to the mean and std of `obs` (N, obs_dim)."""
        mean = obs.mean(0)
        scale = 1.0 / obs.std(0).clamp_min(self.config.obs_std_floor)
        k = self.config.standardize_dims
        if k is not None:
            mean[k:] = 0.0
            scale[k:] = self.config.input_scale
        for net in (self.actor, self.critic, self.critic_target):
            net.obs_mean.copy_(mean)
            net.obs_scale.copy_(scale)
        self.normalizer_fitted = True

    @torch.no_grad()
    def _soft_update(self) -> None:
        for target, online in zip(self._target_params, self._critic_params):
            target.lerp_(online, self.config.tau)

    def state_dict(self) -> dict:
        return {"actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
                "critic_target": self.critic_target.state_dict(),
                "log_alpha": self.log_alpha.detach().cpu(), "actor_opt": self.actor_opt.state_dict(),
                "q_opt": self.q_opt.state_dict(), "alpha_opt": self.alpha_opt.state_dict(),
                "updates": self.updates, "obs_dim": self.obs_dim, "act_dim": self.act_dim,
                "config": self.config.to_dict()}

    NETWORKS = ("actor", "critic", "critic_target")

    def networks(self) -> dict:
        """The actor, critics and temperature as one flat map of float32 arrays
        ("actor.<name>", ..., "log_alpha"): the `agent` message of the wire protocol."""
        out = {f"{net}.{k}": v.detach().cpu().numpy().astype(np.float32)
               for net in self.NETWORKS for k, v in getattr(self, net).state_dict().items()}
        out["log_alpha"] = self.log_alpha.detach().cpu().numpy().astype(np.float32).reshape(1)
        return out

    @staticmethod
    def state_from_networks(flat: dict) -> dict:
        """`networks()`'s map as the network part of a `state_dict` (for `load_networks`)."""
        d = {net: {} for net in SAC.NETWORKS}
        for name, v in flat.items():
            net, _, k = name.partition(".")
            if net in d and k:
                d[net][k] = torch.as_tensor(np.array(v))
        d["log_alpha"] = torch.as_tensor(np.array(flat["log_alpha"], np.float32).reshape(()))
        return d

    def load_networks(self, d: dict) -> None:
        """The actor, critics and temperature of a `state_dict`; the optimisers start afresh.
        The observation normaliser counts as fitted where the networks have trained
        (`d["updates"]` > 0, or no count given)."""
        for k in self.NETWORKS:
            getattr(self, k).load_state_dict(d[k])
        with torch.no_grad():
            self.log_alpha.copy_(torch.as_tensor(d["log_alpha"]).reshape(()).to(self.device))
        self.normalizer_fitted = int(d.get("updates", 1)) > 0

    def load_state_dict(self, d: dict) -> None:
        self.load_networks(d)
        self.actor_opt.load_state_dict(d["actor_opt"])
        self.q_opt.load_state_dict(d["q_opt"])
        self.alpha_opt.load_state_dict(d["alpha_opt"])
        self.updates = int(d["updates"])
        self.normalizer_fitted = self.updates > 0
