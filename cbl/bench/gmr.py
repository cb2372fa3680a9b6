"""`cbl bench gmr`: GMR speed of a task's base skill model (target: a 200-step trajectory
in at most 100 us with K <= 8), against the plain reference implementation."""
from __future__ import annotations

import timeit

import numpy as np

from cbl_core.skill_model import fit_skill_model, gmr_reference

from actors.demo_recording import load_demos
from actors.skills import base_skill_model, demos_dir


def bench_gmr(task: str, k_values=(5, 8), repeats: int = 2000) -> dict:
    base_skill_model(task)  # records and caches the demonstrations if needed
    _, demos = load_demos(demos_dir(task))
    trajs = [d.tool0_poses for d in demos]
    grid, single = np.linspace(0, 1, 200), np.array([0.37])
    out = {"task": task, "repeats": repeats, "models": {}}
    for k in k_values:
        m = fit_skill_model(trajs, k=k, seed=0, task=task)
        theta = m.theta
        traj = min(timeit.repeat(lambda: m.regress(grid, theta), number=repeats, repeat=3)) / repeats
        one = min(timeit.repeat(lambda: m.regress(single, theta), number=repeats, repeat=3)) / repeats
        ref = min(timeit.repeat(lambda: gmr_reference(m, grid, theta), number=20, repeat=3)) / 20
        err = float(np.abs(m.regress(grid) - gmr_reference(m, grid)).max())
        out["models"][k] = {"trajectory_200_us": traj * 1e6, "single_query_us": one * 1e6,
                            "reference_200_us": ref * 1e6, "max_abs_diff": err}
    return out
