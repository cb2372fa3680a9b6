"""Creating task environments by id, with clear errors for bad requests."""
from __future__ import annotations

from cbl_core.errors import CBLError

from .tasks import TASK_IDS

MAX_SEED = 2**31 - 1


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


# Initial conditions by purpose, so training, evaluation and demonstrations never share
# one: demonstrations use seeds 0..999, training 10^6 + ..., validation 3 x 10^7 + ...,
# evaluation 5 x 10^7 + ...
def train_ic_seed(seed: int, episode: int) -> int:
    return (1_000_000 + 100_003 * int(seed) + int(episode)) % (MAX_SEED + 1)


def validation_ic_seed(seed: int, i: int) -> int:
    """ICs for choosing the best policy during training (never evaluation ICs)."""
    return (30_000_000 + 1_013 * int(seed) + int(i)) % (MAX_SEED + 1)


def eval_ic_seed(seed: int, i: int) -> int:
    return (50_000_000 + 1_009 * int(seed) + int(i)) % (MAX_SEED + 1)
