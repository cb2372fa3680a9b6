"""Building a roadmap end to end: pose set -> graph -> subspaces -> edges -> `Roadmap`.
Results are cached by task space and parameters.
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from cbl_core.errors import CBLError
from cbl_core.ur5_collision import UR5CollisionModel
from cbl_core.ur5_model import CAPSULES

from .graph import MotionChecker, task_space_graph
from .pose_set import TaskSpace, build_pose_set
from .roadmap import Roadmap
from .subspaces import decompose

# Bump when the algorithm changes what it builds, so cached roadmaps are rebuilt.
ALGORITHM_VERSION = 1


@dataclass
class HAPParams:
    """Defaults follow the public HAP UR5 example (docs/hap.md), scaled to our grid."""
    epsilon: float = 1.0  # rad: largest L-inf joint change between neighbours in a subspace
    radius: float | None = None  # neighbour radius in the pose metric (m); None: 1.5 x resolution
    joint_step: float = 0.1  # rad: interpolation step of joint-motion collision checks
    c_max: float = 5.0  # cost of a pose a growth leaves unreached
    roots: int = 3  # random roots tried per subspace
    max_subspaces: int = 5
    threshold: float | None = None  # constraint distance (m); None: the grid resolution
    seed: int = 0

    def resolved(self, space: TaskSpace) -> "HAPParams":
        p = HAPParams(**asdict(self))
        p.radius = 1.5 * space.resolution if p.radius is None else p.radius
        p.threshold = space.resolution if p.threshold is None else p.threshold
        for name in ("epsilon", "radius", "joint_step", "c_max", "threshold"):
            v = getattr(p, name)
            if not (np.isfinite(v) and v > 0):
                raise CBLError(f"HAP parameter {name} must be a finite number > 0, got {v}")
        if p.roots < 1 or p.max_subspaces < 1:
            raise CBLError("HAP parameters roots and max_subspaces must be at least 1")
        return p


def fingerprint(space: TaskSpace, params: HAPParams) -> str:
    """Task space, parameters, algorithm version and the robot's collision geometry."""
    robot = [[c.link, list(c.p0), list(c.p1), c.radius] for c in CAPSULES]
    text = json.dumps({"space": space.to_json(), "params": asdict(params), "robot": robot,
                       "algorithm": ALGORITHM_VERSION}, sort_keys=True, default=float)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def build_roadmap(space: TaskSpace, params: HAPParams | None = None, progress=None) -> Roadmap:
    """`progress(stage: str, done: int, total: int)` is called as the build advances."""
    t0 = time.perf_counter()
    params = (params or HAPParams()).resolved(space)
    say = progress or (lambda *a: None)
    model = UR5CollisionModel()
    say("pose set: IK and collision checks", 0, 1)
    ps = build_pose_set(space, model)
    if len(ps.poses) == 0:
        raise CBLError(f"no pose of the {space.task} task space has a valid IK solution")
    say("pose set: IK and collision checks", 1, 1)
    say("task-space graph", 0, 1)
    pairs, adjacency = task_space_graph(ps, params.radius, space.obstacles)
    say("task-space graph", 1, 1)
    checker = MotionChecker(ps, adjacency, space.obstacles, params.epsilon, params.joint_step, model)
    rng = np.random.default_rng(params.seed)
    # Trials: roots x valid root solutions per subspace; an upper bound for the bar.
    total = params.roots * 8 * params.max_subspaces
    count = {"n": 0}

    def on_growth(g):
        count["n"] += 1
        say("subspace growth (roots x root solutions)", count["n"], total)

    subspaces = decompose(checker, params.roots, params.max_subspaces, params.c_max, rng, on_growth)
    m = len(ps.poses)
    subspace = np.full(m, -1)
    q = ps.ik_q[np.arange(m), np.argmax(ps.ik_valid, 1)].copy()  # first valid solution
    for k, g in enumerate(subspaces):
        subspace[g.locked] = k
        q[g.locked] = g.q[g.locked]
    # Renumber by coverage so subspace 0 is the largest (the roadmap).
    sizes = np.array([g.locked.sum() for g in subspaces])
    order = np.argsort(-sizes, kind="stable")
    remap = np.full(len(subspaces) + 1, -1)
    remap[order] = np.arange(len(subspaces))
    subspace = np.where(subspace >= 0, remap[subspace], -1)
    edges = _subspace_edges(pairs, subspace, q, checker)
    meta = {
        "task": space.task, "space": space.to_json(), "params": asdict(params),
        "grid_poses": ps.grid_size, "roadmap_subspace": 0,
        "subspace_costs": [float(subspaces[i].cost) for i in order],
        "subspace_roots": [[int(subspaces[i].root), int(subspaces[i].root_solution)] for i in order],
        "graph_pairs": int(len(pairs)), "motions_checked": int(checker.motions_checked),
        "build_time_s": round(time.perf_counter() - t0, 2),
        "fingerprint": fingerprint(space, (params)), "algorithm_version": ALGORITHM_VERSION,
    }
    return Roadmap(ps.poses, q, subspace, edges, ps.ik_q, ps.ik_valid, meta)


def _subspace_edges(pairs, subspace, q, checker: MotionChecker) -> np.ndarray:
    """Graph neighbours in the same subspace whose locked configurations are within
    epsilon (L-inf) and joined by a collision-free joint motion."""
    if len(pairs) == 0:
        return np.zeros((0, 2), int)
    same = (subspace[pairs[:, 0]] >= 0) & (subspace[pairs[:, 0]] == subspace[pairs[:, 1]])
    cand = pairs[same]
    delta = q[cand[:, 1]] - q[cand[:, 0]]
    close = np.abs(delta).max(1) <= checker.epsilon
    cand, delta = cand[close], delta[close]
    ok = np.ones(len(cand), bool)
    for s in range(0, len(cand), 4096):
        for i in np.unique(cand[s:s + 4096, 0]):
            rows = np.flatnonzero(cand[s:s + 4096, 0] == i) + s
            ok[rows] = checker.motion_free(q[i], delta[rows])
    return cand[ok]


def default_cache_dir() -> Path:
    return Path(os.environ.get("CBL_CACHE", Path.home() / ".cache" / "cbl")) / "hap"


def load_or_build(space: TaskSpace, params: HAPParams | None = None, cache_dir=None,
                  force: bool = False, progress=None) -> tuple[Roadmap, bool]:
    """(roadmap, taken_from_cache). The cache key is the task space and parameters."""
    params = (params or HAPParams()).resolved(space)
    fp = fingerprint(space, params)
    path = Path(cache_dir or default_cache_dir()) / f"{space.task}-{fp}.npz"
    if path.is_file() and not force:
        try:
            rm = Roadmap.load(path, task=space.task)
            if rm.meta.get("fingerprint") == fp:
                return rm, True
        except CBLError:
            pass  # a corrupt cache entry is rebuilt below
    rm = build_roadmap(space, params, progress)
    rm.save(path)
    return rm, False
