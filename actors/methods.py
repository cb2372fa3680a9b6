"""The five methods of Table I and the environment each one trains and runs in.

- `gmm`: the base skill model, no learning (delta theta = 0).
- `sac`: plain SAC on end-effector delta poses every control step (`ee_delta_env`).
- `sac-gmm`: SAC refining theta once per batch of N control steps, unconstrained.
- `sac-gmm-baseline-poses`: the same, ended when a predicted pose leaves the baseline pose set
  (every pose with a valid IK solution).
- `sac-gmm-hap`: the same, ended when a predicted pose leaves the HAP roadmap (the paper's).
The two constrained methods take their pose sets from the task's HAP roadmap, which is
built on first use and then cached (`hap.build.load_or_build`).
"""
from __future__ import annotations

from cbl_core.errors import CBLError
from cbl_core.names import LEARNING, METHODS  # noqa: F401  (re-exported)
from cbl_core.skill_model import SkillModel

from .ee_delta_env import EEDeltaEnv
from .skill_episode import EpisodeConfig, SkillRefinementEnv

CONSTRAINT_KIND = {"sac-gmm-baseline-poses": "baseline", "sac-gmm-hap": "hap"}


def check_method(method: str) -> str:
    if method not in METHODS:
        raise CBLError(f"unknown method {method!r}; choose one of: {', '.join(METHODS)}")
    return method


def constraint_for(task: str, method: str, progress=None):
    kind = CONSTRAINT_KIND.get(method)
    if kind is None:
        return None
    from hap.build import load_or_build

    from .hap_spaces import task_space

    roadmap, _ = load_or_build(task_space(task), progress=progress)
    return roadmap.constraint(kind)


def make_method_env(task: str, method: str, model: SkillModel, config: EpisodeConfig,
                    constraint=None, render_mode=None):
    check_method(method)
    if method == "sac":
        return EEDeltaEnv(task, config)
    return SkillRefinementEnv(task, model, constraint, config, render_mode=render_mode)
