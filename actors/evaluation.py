"""`cbl eval`: a method on held-out ICs, from its checkpoint (or the GMM alone).

Evaluation runs `episodes` ICs from `eval_ic_seed(seed, i)`, which never overlap training,
validation or demonstration ICs, with no observation noise, and the policy acting
deterministically (its mean action). A checkpoint's best validated actor (`actor_best`)
is used where it has one, else its final actor.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from cbl_core.errors import CBLError
from cbl_core.policy import TanhGaussianPolicy
from cbl_core.skill_model import SkillModel

from .envs import check_seed, check_task, eval_ic_seed, validation_ic_seed
from .episode_rollout import run_episode
from .methods import LEARNING, check_method, constraint_for, make_method_env
from .skill_episode import EpisodeConfig, default_config, evaluation_config
from .skills import base_skill_model


def load_policy(data: dict, which: str = "best") -> TanhGaussianPolicy:
    """The actor of a loaded checkpoint: "best" (validated, where there is one) or "final"."""
    from cbl_core.checkpoint import policy_from_checkpoint

    return policy_from_checkpoint(data, which)


def evaluate(task: str, method: str, checkpoint=None, episodes: int = 20, seed: int = 0,
             progress: bool = False, which: str = "best", ics: str = "eval", obs_noise: float = 0.0) -> dict:
    """`which`: the checkpoint's "best" validated actor (where it has one) or its "final" one.
    `ics`: the held-out ICs of `seed` ("eval"), or the run's validation ICs ("validation",
    for the launcher's last validation of a run's final weights). `obs_noise`: Gaussian
    noise (m) on x_o and x_g, from each IC's own seeded generator (none by default)."""
    from cbl_core.checkpoint import load_checkpoint

    check_task(task), check_method(method), check_seed(seed)
    if episodes < 1:
        raise CBLError(f"--episodes must be at least 1, got {episodes}")
    if not 0.0 <= obs_noise < 1.0:
        raise CBLError(f"observation noise must be in [0, 1) m, got {obs_noise}")
    policy = None
    if checkpoint is not None:
        data = load_checkpoint(checkpoint, task=task, method=method)
        model = SkillModel.from_dict(data["skill_model"])
        cfg = EpisodeConfig.from_dict(data["episode_config"])
        if method in LEARNING:
            if "sac" not in data:
                raise CBLError(f"{checkpoint} holds no policy")
            policy = load_policy(data, which)
    elif method in LEARNING:
        raise CBLError(f"method {method} needs --checkpoint (a policy.pt from cbl train)")
    else:
        model = base_skill_model(task, progress=progress)
        cfg = default_config(task)
    cfg = replace(evaluation_config(cfg), obs_noise_std=float(obs_noise))
    env = make_method_env(task, method, model, cfg, constraint_for(task, method, cfg, evaluation=True))
    act_dim = env.action_space.shape[0]
    if policy is not None and act_dim != policy.act_dim:
        raise CBLError(f"checkpoint policy acts in {policy.act_dim} dims, the {method} env needs {act_dim}")

    def act(o):
        return policy.act(o, deterministic=True) if policy is not None else np.zeros(act_dim, np.float32)

    ic_seed = {"eval": eval_ic_seed, "validation": validation_ic_seed}[ics]
    return _evaluate_on(env, act, task, method, episodes, seed, progress, ic_seed)


def evaluate_reference(task: str, episodes: int = 20, seed: int = 0, progress: bool = False,
                       settings: str = "project") -> dict:
    """The hand-written refinement (`reference_refinement`, not learned) on the same ICs
    as `evaluate`, unconstrained, as the labelled reference row of Table I; its delta theta
    steps and bounds are those of `settings`, as the learned methods of that row have."""
    from .reference_refinement import HandWrittenRefinement

    check_task(task), check_seed(seed)
    if episodes < 1:
        raise CBLError(f"--episodes must be at least 1, got {episodes}")
    env = make_method_env(task, "sac-gmm", base_skill_model(task, progress=progress),
                          evaluation_config(default_config(task, settings=settings)))
    reference = HandWrittenRefinement(env)
    return _evaluate_on(env, reference.act, task, "hand-written", episodes, seed, progress)


def _evaluate_on(env, act, task: str, method: str, episodes: int, seed: int, progress: bool,
                 ic_seed=eval_ic_seed) -> dict:
    from tqdm import tqdm

    results = [run_episode(env, ic_seed(seed, i), act)
               for i in tqdm(range(episodes), desc=f"eval {method}", disable=not progress)]
    env.close()
    return {"task": task, "method": method, "episodes": episodes,
            "success_rate": float(np.mean([r["success"] for r in results])),
            "collision_rate": float(np.mean([r["collision"] for r in results])),
            "violation_rate": float(np.mean([r["violation"] for r in results])),
            "mean_return": float(np.mean([r["return"] for r in results])),
            "success_by_ic": [bool(r["success"]) for r in results]}
