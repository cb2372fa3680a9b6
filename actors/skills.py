"""Each task's base skill model f_theta: fitted to the scripted demonstrations.

`base_skill_model(task)` records `DEMOS` demonstrations (IC seeds 0..29, as `make demo`)
unless they are already in the cache, then fits a mixture of the task's K components
(`skill_k`) with seed 0. Both are cached under $CBL_CACHE (default ~/.cache/cbl):
`demos/<task>-v<N>-<source>/trajectory.{h5,json}` and `skills/<task>-k<K>-v<N>-<source>.json`,
N = CACHE_VERSION and <source> a hash of the files that decide what a demonstration is (the task's module, the task base class, the robot, its
tool and the demonstrator), so editing any of them records afresh. K is the task's
`skill_components`: 5 for the paper's three tasks (action dim 35; BIC prefers 8, the top of
its range, but K=5 already keeps the regressed trajectory within 5 mm (mean) of the
demonstrations' mean), 9 for the shelf push, whose refinement must turn and stretch it.
"""
from __future__ import annotations

import hashlib
import os
import sys
from functools import lru_cache
from pathlib import Path

from cbl_core.skill_model import SkillModel, fit_skill_model

from .demo_recording import load_demos, record_demos
from .envs import check_task

SKILL_K = 5  # a fit's default K where no task says otherwise
DEMOS = 30
# Bump when what demonstrations look like changes outside the files `_source_key` hashes
# (e.g. ManiSkill's or SAPIEN's physics): cached demonstrations and models are made afresh.
CACHE_VERSION = 3


def cache_root() -> Path:
    return Path(os.environ.get("CBL_CACHE", Path.home() / ".cache" / "cbl"))


@lru_cache(maxsize=None)
def _source_key(task: str) -> str:
    """8 hex digits over the source files that shape `task`'s demonstrations."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    from cbl_core import ur5_model

    from . import demonstrator, ur5_agent
    from .tasks import common

    modules = [sys.modules[REGISTERED_ENVS[task].cls.__module__], common, ur5_agent, ur5_model, demonstrator]
    digest = hashlib.sha256()
    for m in modules:
        digest.update(Path(m.__file__).read_bytes())
    return digest.hexdigest()[:8]


def demos_dir(task: str) -> Path:
    return cache_root() / "demos" / f"{task}-v{CACHE_VERSION}-{_source_key(check_task(task))}"


def fit_from_demos(demos_path, k: int = SKILL_K, seed: int = 0) -> SkillModel:
    task, demos = load_demos(demos_path)
    return fit_skill_model([d.tool0_poses for d in demos], k=k, seed=seed, task=task)


def skill_k(task: str) -> int:
    """The task's K (its env class's `skill_components`)."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    return int(REGISTERED_ENVS[check_task(task)].cls.skill_components)


def base_skill_model(task: str, progress: bool = False) -> SkillModel:
    k = skill_k(task)
    path = cache_root() / "skills" / f"{task}-k{k}-v{CACHE_VERSION}-{_source_key(task)}.json"
    if path.is_file():
        return SkillModel.load(path)
    demos = demos_dir(task)
    if not (demos / "trajectory.h5").is_file():
        record_demos(task, DEMOS, 0, demos, progress=progress)
    model = fit_from_demos(demos, k=k)
    model.save(path)
    return model
