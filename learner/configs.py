"""The SAC settings each method of Table I trains with: the one public place for them.

Every field that differs from `SACConfig`'s defaults (Haarnoja et al. 2018, SAC-GMM's
public settings) is listed with its reason; docs/results.md holds the measurements.
"""
from __future__ import annotations

from cbl_core.names import SETTINGS
from cbl_core.refinement import SCENE_OBS_DIM

from .sac import SACConfig

# Plain SAC acts every control step: about 40x the transitions of a SAC-GMM episode, so
# fewer updates per transition keep the learner's cost per episode comparable.
PLAIN_SAC = SACConfig(updates_per_transition=0.25, learning_starts=1000)

# SAC-GMM, SAC-GMM with baseline poses and SAC-GMM-HAP (one decision per batch of N steps).
SAC_GMM = SACConfig(
    # Two critic updates per transition, the actor every second one (TD3's delay): the
    # learner's CPU cost stays below the simulator's on 2 cores.
    updates_per_transition=2.0, policy_delay=2,
    learning_starts=400,
    # The actor starts as "change nothing" (zero mean, std 0.1) and learns at SAC's own
    # 3e-4: with the action scaled to the demonstrations' spread (cbl_core.refinement) a
    # slower actor (1e-4, 3e-5) lagged its critic and let the means of the components an
    # IC needs only sometimes drift (the end of the push); measured in
    # docs/notebook/2026-12-14-skill-refinement-settings.md.
    actor_lr=3e-4,
    # ... falling linearly to a tenth of that over the run's budget: the policy settles
    # where it has learned to succeed instead of wandering off it late (at a constant rate
    # the difficult push's final weights fell well below its best validated ones).
    actor_lr_final_fraction=0.1,
    init_alpha=0.01,
    # An L2 pull of the actor's pre-tanh mean to zero: where Q is flat (the many dimensions
    # of delta theta an IC does not need) nothing else stops the mean from drifting, and
    # where tanh saturates Q's gradient vanishes.
    mean_reg=0.1,
    # LayerNorm critics (RLPD, Ball et al. 2023): bounded extrapolation to unseen delta theta.
    critic_layer_norm=True,
    # Standardised observations (SACConfig.normalize_obs): without, the policy collapsed
    # to one delta theta for every IC.
    normalize_obs=True,
    # ... the scene's entries only (x_o and x_g; sac_config's scene_dim): the episode's
    # progress that follows them in s is near zero in the first batch the normaliser is
    # fitted on, and standardised it grew to several standard deviations later (the
    # simple push's seed 1: 82% final, 98% at a fixed scale).
    standardize_dims=SCENE_OBS_DIM,
)


# The paper's settings (cbl_core.names.SETTINGS): the same SAC, without the pull of the
# actor's mean to zero, so that nothing but the constraint keeps exploration near the
# demonstrations (actors.skill_episode.PAPER_DELTA widens it, and drops the action cost).
PAPER_OVERRIDES = {"mean_reg": 0.0}


def sac_config(method: str, settings: str = "project", scene_dim: int = SCENE_OBS_DIM) -> SACConfig:
    """The SAC settings of a learning method under `settings` (a fresh copy). `scene_dim`:
    how many leading entries of s describe the scene (actors.skill_episode.scene_dim: x_o
    and x_g, and x_goal where the task puts it there, as the shelf push does); the
    refinement methods standardise all of them."""
    if settings not in SETTINGS:
        raise ValueError(f"settings must be one of {SETTINGS}, got {settings!r}")
    cfg = (PLAIN_SAC if method == "sac" else SAC_GMM).to_dict()
    if settings == "paper" and method != "sac":
        cfg.update(PAPER_OVERRIDES)
    if cfg["standardize_dims"] is not None:
        cfg["standardize_dims"] = int(scene_dim)
    return SACConfig(**cfg)
