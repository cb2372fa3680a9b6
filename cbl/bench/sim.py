"""`cbl bench sim`: single-process control steps/s of each task against ManiSkill's PushCube-v1.

Every env runs in this one process on one thread (OMP and torch set to 1 thread, as in an
actor), with joint-position control, the default state observation and dense reward, the
robot sweeping a small sinusoid around its start configuration so contacts and the solver
do real work. Episodes reset when they end; resets are counted inside the timing, as an
actor pays them too. Both figures come from the same run, so their ratio is meaningful on
a noisy shared machine.
"""
from __future__ import annotations

import time

import numpy as np

from actors.envs import make_env
from actors.tasks import TASK_IDS

from .targets import TARGETS

REFERENCE = "PushCube-v1"


def _steps_per_second(env, steps: int, warmup: int = 20) -> float:
    env.reset(seed=0)
    # Joint targets around the start: the first action-dim joints (Panda: 7 arm + gripper).
    dim = env.action_space.shape[-1]
    q0 = env.unwrapped.agent.robot.get_qpos()[0].cpu().numpy()[:dim].copy()
    t0 = None
    for i in range(warmup + steps):
        if i == warmup:
            t0 = time.perf_counter()
        a = (q0 + 0.1 * np.sin(0.05 * i)).astype(np.float32)
        _, _, term, trunc, _ = env.step(a)
        if bool(term) or bool(trunc):
            env.reset()
    return steps / (time.perf_counter() - t0)


def bench_sim(steps: int = 2000, repeats: int = 3) -> dict:
    """{"tasks": {id: steps/s}, "reference": {id: steps/s}, "ratio": {id: x}}; the best of
    `repeats` interleaved rounds (the least disturbed by other load)."""
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401
    import torch

    torch.set_num_threads(1)
    envs = {t: make_env(t, control_mode="pd_joint_pos") for t in TASK_IDS}
    envs[REFERENCE] = gym.make(REFERENCE, control_mode="pd_joint_pos", sim_backend="physx_cpu")
    best = {k: 0.0 for k in envs}
    for _ in range(repeats):
        for name, env in envs.items():
            best[name] = max(best[name], _steps_per_second(env, steps))
    for env in envs.values():
        env.close()
    ref = best[REFERENCE]
    return {"steps": steps, "repeats": repeats,
            "tasks": {t: best[t] for t in TASK_IDS}, "reference": {REFERENCE: ref},
            "ratio": {t: best[t] / ref for t in TASK_IDS},
            "target": dict(TARGETS["sim"])}
