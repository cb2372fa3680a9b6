"""How much of what the demonstrations do lies on a roadmap (HAP acceptance check)."""
from __future__ import annotations

import numpy as np

from cbl_core.errors import CBLError

from actors.demo_recording import load_demos


def demo_coverage(roadmap, demos_path) -> dict:
    """Fraction of the demonstrations' tool0 poses within the constraint threshold of the
    roadmap (HAP) and of the baseline pose set, with the worst distances."""
    task, demos = load_demos(demos_path)
    if task != roadmap.task:
        raise CBLError(f"demonstrations are of {task} but the roadmap was built for {roadmap.task}")
    poses = np.concatenate([d.tool0_poses for d in demos])
    out = {"task": task, "demos": len(demos), "poses": int(len(poses))}
    for kind in ("hap", "baseline"):
        c = roadmap.constraint(kind)
        d, _ = c.distance(poses)
        out[kind] = {"fraction_within": float(np.mean(d <= c.threshold)), "threshold": c.threshold,
                     "max_distance": float(d.max()), "p99_distance": float(np.quantile(d, 0.99))}
    return out
