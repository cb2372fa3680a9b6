"""The five methods of Table I and the environment each one trains and runs in.

- `gmm`: the base skill model, no learning (delta theta = 0).
- `sac`: plain SAC on end-effector delta poses every control step (`ee_delta_env`).
- `sac-gmm`: SAC refining theta once per batch of N control steps, unconstrained.
- `sac-gmm-baseline-poses`: the same, ended when a predicted pose leaves the baseline pose set
  (every pose with a valid IK solution).
- `sac-gmm-hap`: the same, ended when a predicted pose leaves the HAP roadmap (the paper's).
- `sac-gmm-hap-clearance`: HAP with this project's tool-clearance check at the poses the
  arm will reach (hap/roadmap.py), whatever the settings.
The first two constrained methods check what the episode config's `constraint_mode` says:
the paper's membership (the paper's settings) or membership with the tool check (this
project's). Both HAP methods hold the arm to the roadmap's IK branch where the episode
config's `hap_branch` says so (the shelf); with its `execution` "roadmap" they also execute
each pose in the roadmap's IK branch, not nearest-IK. All take their pose sets from the task's HAP
roadmap, which is built on first use and then cached (`hap.build.load_or_build`).
"""
from __future__ import annotations

from cbl_core.errors import CBLError
from cbl_core.names import LEARNING, METHODS  # noqa: F401  (re-exported)
from cbl_core.skill_model import SkillModel

from .ee_delta_env import EEDeltaEnv
from .skill_episode import EpisodeConfig, SkillRefinementEnv

CONSTRAINT_KIND = {"sac-gmm-baseline-poses": "baseline", "sac-gmm-hap": "hap", "sac-gmm-hap-clearance": "hap"}


def check_method(method: str) -> str:
    if method not in METHODS:
        raise CBLError(f"unknown method {method!r}; choose one of: {', '.join(METHODS)}")
    return method


def constraint_mode(method: str, config: EpisodeConfig | None) -> str | None:
    """The mode of the method's constraint under `config` (None: unconstrained)."""
    if method not in CONSTRAINT_KIND:
        return None
    if method == "sac-gmm-hap-clearance" or config is None:
        return "clearance"
    return config.constraint_mode


def constraint_for(task: str, method: str, config: EpisodeConfig | None = None, progress=None,
                   evaluation: bool = False):
    """The method's constraint hook (None: unconstrained) under `config` (None: this
    project's settings); `evaluation`: for an evaluation, which the paper's settings run
    unconstrained (`config.constrain_evaluation`)."""
    mode = constraint_mode(method, config)
    if mode is None or (evaluation and config is not None and not config.constrain_evaluation):
        return None
    from hap.build import load_or_build

    from .hap_spaces import task_space

    roadmap, _ = load_or_build(task_space(task), progress=progress)
    kind = CONSTRAINT_KIND[method]
    return roadmap.constraint(kind, mode=mode, branch=kind == "hap" and config is not None and config.hap_branch)


def make_method_env(task: str, method: str, model: SkillModel, config: EpisodeConfig,
                    constraint=None, render_mode=None):
    """The method's env; with `config.execution == "roadmap"`, HAP's methods also execute
    in the roadmap's IK branch (whether or not a constraint is checked, as in evaluation
    under the paper's settings)."""
    check_method(method)
    if method == "sac":
        return EEDeltaEnv(task, config)
    env = SkillRefinementEnv(task, model, constraint, config, render_mode=render_mode)
    if config.execution == "roadmap" and CONSTRAINT_KIND.get(method) == "hap":
        env.branch_reference = branch_reference(task)
    return env


def branch_reference(task: str):
    """HAP's roadmap as a constraint with its configurations: what execution "roadmap"
    follows (hap/roadmap.py)."""
    from hap.build import load_or_build

    from .hap_spaces import task_space

    roadmap, _ = load_or_build(task_space(task))
    return roadmap.constraint("hap", mode="paper", branch=True)
