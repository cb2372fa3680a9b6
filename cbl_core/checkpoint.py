"""Checkpoints: one torch file holding everything an evaluation needs. The format sits
below the learner that writes it and the actors, bridge and studies that read it.

`policy.pt` is a dict saved with torch.save (plain tensors, dicts, lists and numbers, so
it loads with weights_only=True):
- "format", "version";
- "task" and "method";
- "skill_model" (SkillModel.to_dict);
- "episode_config" and "sac_config" (dicts);
- "sac" (SAC.state_dict: networks, optimisers, temperature, update count), absent for gmm;
- "actor_best" and "selection": the actor with the best validation success, and when;
- "counters" (episodes, transitions, updates, seconds);
- optionally "replay" (ReplayBuffer.state_dict).
It is written atomically: a crash mid-write leaves the previous checkpoint intact.
The repository's committed policies (results/policies/<task>-<method>.pt) are found with
`committed_policy`. torch is imported where a file is read or written, so that the CLI's
parsers, which name these paths, start without it.
"""
from __future__ import annotations

import math
from pathlib import Path

from cbl_core.atomic import atomic_path
from cbl_core.errors import CBLError

FORMAT = "cbl-checkpoint"
VERSION = 1
COMMITTED_POLICIES = Path(__file__).resolve().parents[1] / "results" / "policies"


def committed_policy(task: str, method: str = "sac-gmm-hap") -> Path:
    """The repository's committed policy of a method on a task (pi-hat of the bridge and the
    bootstrap study); it may not exist."""
    return COMMITTED_POLICIES / f"{task}-{method}.pt"


def save_checkpoint(path, payload: dict) -> None:
    import torch

    data = dict(payload, format=FORMAT, version=VERSION)
    with atomic_path(Path(path)) as tmp:
        torch.save(data, tmp)


def _finite(obj) -> bool:
    import torch

    if isinstance(obj, torch.Tensor):
        return bool(torch.isfinite(obj).all()) if obj.is_floating_point() else True
    if isinstance(obj, dict):
        return all(_finite(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return all(_finite(v) for v in obj)
    if isinstance(obj, float):
        return math.isfinite(obj)
    return True


def load_checkpoint(path, task: str | None = None, method: str | None = None) -> dict:
    import torch

    path = Path(path)
    if not path.is_file():
        raise CBLError(f"checkpoint {path} not found")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for a bad file
        raise CBLError(f"{path} is not a readable checkpoint ({e.__class__.__name__})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CBLError(f"{path} is not a CBL checkpoint")
    if data.get("version") != VERSION:
        raise CBLError(f"{path} has checkpoint version {data.get('version')}, expected {VERSION}")
    if task is not None and data.get("task") != task:
        raise CBLError(f"{path} is a checkpoint for {data.get('task')}, not {task}")
    if method is not None and data.get("method") != method:
        raise CBLError(f"{path} is a checkpoint of method {data.get('method')}, not {method}")
    if not all(_finite(data.get(k, {})) for k in ("sac", "skill_model", "actor_best")):
        raise CBLError(f"{path} holds NaN or infinite values")
    return data


def policy_from_checkpoint(data: dict, which: str = "best"):
    """The refinement policy of a loaded checkpoint: "best" (the validated actor where
    there is one) or "final" (the last one trained)."""
    from cbl_core.policy import TanhGaussianPolicy

    s, cfg = data["sac"], data["sac_config"]
    policy = TanhGaussianPolicy(int(s["obs_dim"]), int(s["act_dim"]), int(cfg["hidden"]), float(cfg["input_scale"]))
    weights = data["actor_best"] if which == "best" and "actor_best" in data else s["actor"]
    try:
        policy.load_state_dict(weights)
    except (RuntimeError, KeyError) as e:
        raise CBLError(f"the checkpoint's policy does not fit its own settings: {' '.join(str(e).split())[:200]}") from None
    return policy
