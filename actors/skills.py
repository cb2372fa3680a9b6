"""Each task's base skill model f_theta: fitted to the scripted demonstrations.

`base_skill_model(task)` records `DEMOS` demonstrations (IC seeds 0..29, as `make demo`)
unless they are already in the cache, then fits a K=SKILL_K mixture with seed 0. Both are
cached under $CBL_CACHE (default ~/.cache/cbl): `demos/<task>-v<N>/trajectory.{h5,json}` and
`skills/<task>-k5-v<N>.json`, N = CACHE_VERSION. K=5 is fixed for every task (action dim 35). BIC prefers 8, the top
of its range, but K=5 already keeps the regressed trajectory within 5 mm (mean) of the
demonstrations' mean.
"""
from __future__ import annotations

import os
from pathlib import Path

from cbl_core.skill_model import SkillModel, fit_skill_model

from .demo_recording import load_demos, record_demos
from .envs import check_task

SKILL_K = 5
DEMOS = 30
# Bump when the demonstrator or a task changes what demonstrations look like (waypoints,
# timing, tool, start noise): cached demonstrations and models are then made afresh.
CACHE_VERSION = 3  # 3: the shelf push (its beam, its start posture)


def cache_root() -> Path:
    return Path(os.environ.get("CBL_CACHE", Path.home() / ".cache" / "cbl"))


def demos_dir(task: str) -> Path:
    return cache_root() / "demos" / f"{task}-v{CACHE_VERSION}"


def fit_from_demos(demos_path, k: int = SKILL_K, seed: int = 0) -> SkillModel:
    task, demos = load_demos(demos_path)
    return fit_skill_model([d.tool0_poses for d in demos], k=k, seed=seed, task=task)


def base_skill_model(task: str, progress: bool = False) -> SkillModel:
    check_task(task)
    path = cache_root() / "skills" / f"{task}-k{SKILL_K}-v{CACHE_VERSION}.json"
    if path.is_file():
        return SkillModel.load(path)
    demos = demos_dir(task)
    if not (demos / "trajectory.h5").is_file():
        record_demos(task, DEMOS, 0, demos, progress=progress)
    model = fit_from_demos(demos)
    model.save(path)
    return model
