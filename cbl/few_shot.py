"""Few-shot refinement (paper section IV-C): adapt a policy to one initial condition.

It starts from the bootstrapped policy pi-hat of a checkpoint (its actor, critics and
temperature), or from an untrained policy (the GMM: a zero-mean actor), and refines it on
one fixed IC in simulation. Each refinement episode is
1. unless the latest execution succeeded: `explore` rollouts of the stochastic policy on
   the IC, into a replay of this IC only, and `updates_per_episode` SAC updates on it;
2. one rollout of the deterministic policy on the IC: the execution whose success is
   reported (on hardware, the pose batch the robot runs).
A policy that succeeded is not refined further: on the robot, a working skill is kept.
Before the first episode the deterministic policy runs once as it is (`zero_shot`).
It needs no distributed system: the bridge runs it beside the robot on its mirrored
scene, whose state arrives as the IC.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from actors.episode_rollout import run_episode
from actors.methods import LEARNING, check_method, constraint_for, make_method_env
from actors.skill_episode import EpisodeConfig, default_config
from actors.skills import base_skill_model
from cbl_core.errors import CBLError
from cbl_core.skill_model import SkillModel
from learner.checkpoint import load_checkpoint
from learner.configs import sac_config
from learner.replay import ReplayBuffer
from learner.sac import SAC, SACConfig


@dataclass
class FewShotConfig:
    explore: int = 1  # stochastic rollouts per refinement episode (simulation only)
    updates_per_episode: int = 64  # SAC updates per refinement episode
    batch_size: int = 64  # a single IC's replay is small: sampled with replacement


def refine(task: str, checkpoint=None, ic_seed: int = 0, episodes: int = 5, method: str = "sac-gmm-hap",
           config: FewShotConfig | None = None, initial_condition: dict | None = None, seed: int = 0) -> dict:
    """Refine on the IC of `ic_seed` (entries of `initial_condition` override it, as a
    mirrored scene would) for `episodes` refinement episodes, from `checkpoint`'s policy
    or, without one, from the untrained policy."""
    t0 = time.perf_counter()
    cfg = config or FewShotConfig()
    if episodes < 1:
        raise CBLError(f"--episodes must be at least 1, got {episodes}")
    if checkpoint is not None:
        data = load_checkpoint(checkpoint, task=task)
        method = data["method"]
        if method not in LEARNING or "sac" not in data:
            raise CBLError(f"{checkpoint} holds no policy to refine")
        model = SkillModel.from_dict(data["skill_model"])
        ep_cfg = EpisodeConfig(**data["episode_config"])
        s = data["sac"]
        sac = SAC(int(s["obs_dim"]), int(s["act_dim"]), SACConfig(**data["sac_config"]), device="cpu", seed=seed)
        sac.load_state_dict(s)
    else:
        check_method(method)
        model = base_skill_model(task)
        ep_cfg = default_config(task, training=True)
        sac = None
    if method == "sac":
        raise CBLError("few-shot refinement refines a skill (sac-gmm methods), not plain SAC")
    env = make_method_env(task, method, model, replace(ep_cfg, obs_noise_std=0.0), constraint_for(task, method))
    if sac is None:
        sac = SAC(env.observation_space.shape[0], env.action_space.shape[0], sac_config(method), device="cpu",
                  seed=seed)
    elif env.action_space.shape[0] != sac.act_dim or env.observation_space.shape[0] != sac.obs_dim:
        raise CBLError(f"{checkpoint}'s policy does not fit the {method} env of {task}")
    options = {"initial_condition": initial_condition} if initial_condition else None
    replay = ReplayBuffer(episodes * cfg.explore * ep_cfg.batches, sac.obs_dim, sac.act_dim, seed=seed)
    def execute() -> bool:
        return run_episode(env, ic_seed, lambda o: sac.act(o, True), options=options)["success"]

    zero_shot = ok = execute()
    successes = []
    for _ in range(episodes):
        if not ok:
            for _ in range(cfg.explore):
                for tr in run_episode(env, ic_seed, sac.act, options=options)["transitions"]:
                    replay.add(*tr)
            for _ in range(cfg.updates_per_episode):
                sac.update(replay.sample(cfg.batch_size))
            ok = execute()
        successes.append(ok)
    env.close()
    first = next((i + 1 for i, ok in enumerate(successes) if ok), None)
    return {"task": task, "ic_seed": ic_seed, "episodes": episodes, "success_by_episode": successes,
            "first_success": first, "zero_shot": zero_shot, "seconds": round(time.perf_counter() - t0, 2)}
