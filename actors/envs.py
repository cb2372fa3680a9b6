"""Creating task environments by id, with clear errors for bad requests."""
from __future__ import annotations

from cbl_core.errors import CBLError
from cbl_core.names import MAX_SEED, TASK_IDS, eval_ic_seed, train_ic_seed, validation_ic_seed  # noqa: F401


def check_task(task: str) -> str:
    if task not in TASK_IDS:
        raise CBLError(f"unknown task {task!r}; choose one of: {', '.join(TASK_IDS)}")
    return task


def check_seed(seed: int) -> int:
    if not 0 <= int(seed) <= MAX_SEED:
        raise CBLError(f"seed must be an integer in [0, {MAX_SEED}], got {seed}")
    return int(seed)


def make_env(task: str, control_mode: str = "pd_joint_pos", sim_backend: str = "physx_cpu", **kwargs):
    """gym.make for a CBL task (or any registered ManiSkill id when `allow_any`)."""
    import gymnasium as gym

    check_task(task)
    try:
        return gym.make(task, control_mode=control_mode, sim_backend=sim_backend, **kwargs)
    except RuntimeError as e:
        if "rendering device" in str(e):
            raise CBLError("no Vulkan device: run `bash deploy/setup-vulkan.sh` (or `make setup`)") from e
        raise

