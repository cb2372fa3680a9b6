"""`cbl bench hap`: the constraint query's speed, and HAP against free IK choice.

The query benchmark draws poses uniformly in the task's workspace box, with orientations
from its orientation set perturbed by up to 0.2 rad, and times one batched query on one
thread. The query includes the tool check against the task's obstacles, the drawer's
cabinet placed as its first evaluation IC puts it.
"""
from __future__ import annotations

import time

import numpy as np

from cbl_core import ur5_kinematics as kin
from hap.build import load_or_build
from hap.compare import smoothness_comparison

from actors.hap_spaces import task_space


def bench_hap(task: str, queries: int = 200_000, pairs: int = 300, seed: int = 0) -> dict:
    space = task_space(task)
    rm, cached = load_or_build(space)
    rng = np.random.default_rng(seed)
    pos = rng.uniform(space.lower, space.upper, size=(queries, 3))
    base = np.asarray(space.orientations)[rng.integers(len(space.orientations), size=queries)]
    R = kin.axis_angle_to_matrix(base) @ kin.axis_angle_to_matrix(rng.uniform(-0.2, 0.2, (queries, 3)))
    poses = np.concatenate([pos, kin.matrix_to_axis_angle(R)], 1)
    from actors.envs import eval_ic_seed, make_env

    env = make_env(task, control_mode="pd_joint_pos", obs_mode="none")
    env.reset(seed=eval_ic_seed(0, 0))
    ic_obstacles = env.unwrapped.ic_obstacles()
    env.close()
    query = {}
    for kind in ("hap", "baseline"):
        c = rm.constraint(kind)
        c.set_ic_obstacles(ic_obstacles)
        c.passes(poses[:1000])  # warm-up
        t0 = time.perf_counter()
        ok = c.passes(poses)
        dt = time.perf_counter() - t0
        query[kind] = {"queries": queries, "seconds": dt, "poses_per_s": queries / dt,
                       "pass_fraction": float(ok.mean()), "obstacles_checked": len(c.obstacles)}
    comp = smoothness_comparison(rm, pairs=pairs, seed=seed)
    smoother = (comp["hap"]["length_rad"]["mean"] < comp["free_ik"]["length_rad"]["mean"]
                and comp["hap"]["max_jump_rad"]["mean"] < comp["free_ik"]["max_jump_rad"]["mean"])
    return {"task": task, "poses": int(len(rm.poses)), "roadmap_poses": int(rm.roadmap_mask.sum()),
            "build_time_s": rm.meta["build_time_s"], "from_cache": cached, "query": query,
            "smoothness": comp, "hap_smoother": bool(smoother)}
