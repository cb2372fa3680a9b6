"""Roadmaps on disk and the constraint query.

One `.npz` per roadmap holds these arrays:
- `poses` (M x 6: x, y, z and axis-angle, UR base frame): the pose set, i.e. every grid
  pose with at least one valid IK solution (this is also the "baseline poses" set);
- `q` (M x 6): the configuration locked to each pose, or, for a pose in no subspace, its
  first valid IK solution;
- `subspace` (M, int): which subspace each pose belongs to, -1 for none;
- `edges` (E x 2, int): pose pairs joined inside a subspace;
- `ik_q` (M x 8 x 6) and `ik_valid` (M x 8): all IK solutions and which are valid;
- `meta`: a JSON string with the task, the parameters (epsilon, radius, resolution, ...),
  the task space, coverage, build time and a fingerprint.
The roadmap proper is the subspace with the largest coverage (`meta["roadmap_subspace"]`).

The constraint query has two modes (`Roadmap.constraint(kind, mode)`, CONSTRAINT_MODES):
- `paper`, the paper's check alone: membership of the nearest grid pose. A pose is
  admitted when the grid pose nearest it, in the metric of `metric.py`, is an allowed one
  (a pose HAP or the baseline excluded does not count as reached by its neighbours), and
  it lies within the threshold of it (poses off the grid's edge);
- `clearance`, this project's extension (and its earlier default): membership within the
  threshold of any allowed pose, plus the tool clearance below.
HAP's constraint can also hold the arm to the roadmap's configurations (`branch=True`,
`Roadmap.constraint`): the roadmap stores one configuration per pose, where the baseline
only knows that some IK solution exists. Given the joint targets the controller will
track the poses with (`passes(poses, reached, q)`), a pose whose target lies more than the
roadmap's epsilon (in the largest joint step) from the configuration of the roadmap pose
nearest it is refused: the arm would execute it in another IK branch, outside the
subspace. Without `q` (a caller that does not track) the check cannot apply.
Membership keeps the skill inside the roadmap's reachable, smoothly connected poses:
- tool clearance: the pusher rod and paddle keep `tool_margin` from the task's obstacles
  at that pose, or, where the caller knows it, at the pose the arm will reach while it
  tracks that one (`passes(poses, reached)`: the arm lags the command and cuts its
  corners, by millimetres, and the tools work millimetres from the obstacles)
  (`cbl_core.ur5_collision.tool_clear`). The tools of these tasks work
  millimetres above the table and beside the wall, and a grid of poses centimetres apart
  cannot draw that boundary: within the threshold of a grid pose 6 mm above the table lie
  poses 3 cm inside it. The tool is rigid on tool0, so this needs no IK. The obstacles are
  the task space's static ones (in `meta`), plus those the episode's IC placed
  (`set_ic_obstacles`: the drawer's cabinet, which moves between ICs).
"""
from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from cbl_core.atomic import atomic_path
from cbl_core.errors import CBLError
from cbl_core.names import CONSTRAINT_MODES
from cbl_core.ur5_collision import Box, tool_clear
from cbl_core.ur5_kinematics import wrap_angle

from .metric import ORIENTATION_WEIGHT, pose_embedding

FORMAT = "cbl-hap-roadmap"
FORMAT_VERSION = 1
REQUIRED = {"poses": 2, "q": 2, "subspace": 1, "edges": 2, "meta": 0}
# Clearance the tool must keep from every obstacle at each predicted pose (m). Half a
# millimetre: the physics' contacts start just before the shapes touch, and the tracking
# prediction is off by about that much near the table. It stays well below the
# demonstrations' own clearance (the pusher passes 6 mm over the table) and the GMM's
# (1.5 mm at its lowest); docs/hap.md measures the choice.
TOOL_MARGIN = 0.0005


@dataclass
class Roadmap:
    poses: np.ndarray
    q: np.ndarray
    subspace: np.ndarray
    edges: np.ndarray
    ik_q: np.ndarray
    ik_valid: np.ndarray
    meta: dict

    @property
    def task(self) -> str:
        return self.meta["task"]

    @property
    def roadmap_subspace(self) -> int:
        return int(self.meta["roadmap_subspace"])

    @property
    def roadmap_mask(self) -> np.ndarray:
        return self.subspace == self.roadmap_subspace

    @property
    def obstacles(self) -> list:
        """The static obstacles the roadmap was built against (`cbl_core.ur5_collision.Box`)."""
        return [Box.from_json(b) for b in self.meta["space"].get("obstacles", [])]

    def constraint(self, kind: str = "hap", threshold: float | None = None,
                   tool_margin: float | None = TOOL_MARGIN, mode: str = "clearance",
                   branch: bool = False) -> "PoseConstraint":
        """`hap`: the largest subspace; `baseline`: every pose with a valid IK solution.
        `mode` (module docstring): "paper", the nearest grid pose allowed, no tool check;
        "clearance", within the threshold of an allowed pose and the tool `tool_margin`
        clear (`tool_margin=None`: membership alone). `branch` (HAP only): the tracked
        configuration must also be the roadmap's (module docstring)."""
        threshold = float(self.meta["params"]["threshold"] if threshold is None else threshold)
        if kind not in ("hap", "baseline"):
            raise CBLError(f"unknown constraint kind {kind!r} (hap or baseline)")
        if mode not in CONSTRAINT_MODES:
            raise CBLError(f"unknown constraint mode {mode!r} ({' or '.join(CONSTRAINT_MODES)})")
        if branch and kind != "hap":
            raise CBLError("only HAP's roadmap holds one configuration per pose: branch needs kind 'hap'")
        mask = self.roadmap_mask if kind == "hap" else np.ones(len(self.poses), bool)
        name = f"{kind}:{self.task}" + (":paper" if mode == "paper" else "") + (":branch" if branch else "")
        branch_args = dict(configurations=self.q[mask], branch_tolerance=float(self.meta["params"]["epsilon"])) \
            if branch else {}
        if mode == "paper":
            return PoseConstraint(self.poses[mask], threshold, name, obstacles=self.obstacles, tool_margin=None,
                                  excluded_poses=self.excluded_grid_poses(mask), **branch_args)
        return PoseConstraint(self.poses[mask], threshold, name, obstacles=self.obstacles, tool_margin=tool_margin,
                              **branch_args)

    def grid_poses(self) -> np.ndarray:
        """Every pose of the grid the roadmap was built on (meta's task space), also those
        with no valid IK solution, which the pose set dropped."""
        from .pose_set import TaskSpace

        sp = self.meta["space"]
        return TaskSpace(self.task, tuple(sp["lower"]), tuple(sp["upper"]), float(sp["resolution"]),
                         sp["orientations"]).grid_poses()

    def excluded_grid_poses(self, mask: np.ndarray) -> np.ndarray:
        """The grid poses outside `poses[mask]`: those with no valid IK solution and, for
        HAP, those of the pose set outside the roadmap."""
        grid = self.grid_poses()
        d, _ = cKDTree(pose_embedding(self.poses[mask])).query(pose_embedding(grid), k=1)
        return grid[d > 1e-9]

    # ------------------------------------------------------------------ storage
    def save(self, path) -> None:
        path = Path(path)
        if path.suffix != ".npz":
            raise CBLError(f"roadmap files end in .npz, got {path.name}")
        meta = dict(self.meta, format=FORMAT, format_version=FORMAT_VERSION)
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez_compressed(f, poses=self.poses, q=self.q, subspace=self.subspace,
                                    edges=self.edges, ik_q=self.ik_q, ik_valid=self.ik_valid,
                                    meta=np.array(json.dumps(meta)))

    @classmethod
    def load(cls, path, task: str | None = None) -> "Roadmap":
        """Load and validate; `task` (if given) must match the one it was built for."""
        path = Path(path)
        if not path.is_file():
            raise CBLError(f"roadmap file {path} not found")
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
            raise CBLError(f"{path} is not a readable .npz roadmap ({e.__class__.__name__})") from None
        for k, ndim in REQUIRED.items():
            if k not in arrays or arrays[k].ndim != ndim:
                raise CBLError(f"{path} is not a CBL HAP roadmap (missing or malformed {k!r})")
        try:
            meta = json.loads(str(arrays["meta"]))
        except ValueError:
            raise CBLError(f"{path}: its meta is not valid JSON") from None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise CBLError(f"{path} is not a CBL HAP roadmap (format {meta.get('format') if isinstance(meta, dict) else None!r})")
        if meta.get("format_version") != FORMAT_VERSION:
            raise CBLError(f"{path} has roadmap format version {meta.get('format_version')}, expected {FORMAT_VERSION}")
        m = len(arrays["poses"])
        shapes_ok = (arrays["poses"].shape == (m, 6) and arrays["q"].shape == (m, 6)
                     and arrays["subspace"].shape == (m,) and arrays["edges"].shape[1:] == (2,)
                     and arrays.get("ik_q", np.zeros((m, 8, 6))).shape == (m, 8, 6))
        if not shapes_ok:
            raise CBLError(f"{path}: array shapes do not agree")
        if not np.isfinite(arrays["poses"]).all() or not np.isfinite(arrays["q"]).all():
            raise CBLError(f"{path}: poses or q hold NaN or infinite values")
        for k in ("edges", "subspace"):
            if not np.issubdtype(arrays[k].dtype, np.integer):
                raise CBLError(f"{path}: {k} must be integers, not {arrays[k].dtype}")
        if len(arrays["edges"]) and (arrays["edges"].min() < 0 or arrays["edges"].max() >= m):
            raise CBLError(f"{path}: edges index poses that do not exist")
        missing = [k for k in ("task", "params", "space", "roadmap_subspace") if k not in meta]
        if missing or not all(k in meta.get("params", {}) for k in ("epsilon", "radius", "threshold")):
            raise CBLError(f"{path}: its meta lacks {', '.join(missing) or 'parameters'}")
        try:
            obstacles = meta["space"].get("obstacles", []) if isinstance(meta["space"], dict) else None
            [Box.from_json(b) for b in obstacles]
        except (TypeError, KeyError, AttributeError, ValueError) as e:
            raise CBLError(f"{path}: its obstacles are malformed ({e})") from None
        sub = arrays["subspace"]
        if sub.min(initial=-1) < -1 or not np.any(sub == meta["roadmap_subspace"]):
            raise CBLError(f"{path}: subspace labels are out of range or the roadmap subspace is empty")
        if "ik_valid" in arrays and arrays["ik_valid"].shape != (m, 8):
            raise CBLError(f"{path}: ik_valid has shape {arrays['ik_valid'].shape}, expected ({m}, 8)")
        if task is not None and meta.get("task") != task:
            raise CBLError(f"{path} was built for {meta.get('task')}, not {task}")
        return cls(arrays["poses"], arrays["q"], arrays["subspace"].astype(int),
                   arrays["edges"].astype(int), arrays.get("ik_q", np.full((m, 8, 6), np.nan)),
                   arrays.get("ik_valid", np.zeros((m, 8), bool)), meta)

    def info(self) -> dict:
        """Sizes and parameters, and where HAP's mechanism has something to do:
        `roadmap_fraction`, the roadmap's share of the baseline pose set (1.0: HAP admits
        what the baseline does), and `subspaces_over_5_percent`, the subspaces (IK branches
        apart) that hold more than 5% of the poses."""
        ids, counts = np.unique(self.subspace[self.subspace >= 0], return_counts=True)
        m = len(self.poses)
        return {"task": self.task, "roadmap_fraction": float(self.roadmap_mask.sum() / m),
                "subspaces_over_5_percent": int(np.sum(counts > 0.05 * m)), "poses": m, "grid_poses": self.meta.get("grid_poses"),
                "subspaces": len(ids), "roadmap_subspace": self.roadmap_subspace,
                "coverage": {int(i): {"poses": int(c), "fraction": float(c / m)} for i, c in zip(ids, counts)},
                "edges": int(len(self.edges)), "epsilon": self.meta["params"]["epsilon"],
                "radius": self.meta["params"]["radius"], "resolution": self.meta["space"]["resolution"],
                "threshold": self.meta["params"]["threshold"],
                "build_time_s": self.meta.get("build_time_s"), "fingerprint": self.meta.get("fingerprint")}


class PoseConstraint:
    """The constraint hook: is every predicted pose within `threshold` of an allowed pose,
    with the tool clear of the obstacles (module docstring)?"""

    def __init__(self, allowed_poses: np.ndarray, threshold: float, name: str = "",
                 weight: float = ORIENTATION_WEIGHT, obstacles=(), tool_margin: float | None = TOOL_MARGIN,
                 excluded_poses: np.ndarray | None = None, configurations: np.ndarray | None = None,
                 branch_tolerance: float | None = None):
        """`excluded_poses`: grid poses that are not allowed (the paper's mode): a pose nearer
        one of them than every allowed pose is no member, however near it is.
        `configurations` (one per allowed pose) and `branch_tolerance` (rad): the branch
        check of `passes(q=...)` (module docstring)."""
        if len(allowed_poses) == 0:
            raise CBLError(f"constraint {name} has no allowed poses")
        self.allowed = np.asarray(allowed_poses, float)
        self.configurations = None if configurations is None else np.asarray(configurations, float)
        if self.configurations is not None and (self.configurations.shape != (len(self.allowed), 6)
                                                or branch_tolerance is None or not branch_tolerance > 0):
            raise CBLError(f"constraint {name}: one configuration per allowed pose and a positive branch tolerance")
        self.branch_tolerance = None if branch_tolerance is None else float(branch_tolerance)
        self.threshold = float(threshold)
        self.weight = weight
        self.name = name
        self.static_obstacles = list(obstacles)
        self.ic_obstacles: list = []
        self.tool_margin = tool_margin
        self._tree = cKDTree(pose_embedding(self.allowed, weight))
        self.excluded = None if excluded_poses is None else np.asarray(excluded_poses, float).reshape(-1, 6)
        self._excluded_tree = (cKDTree(pose_embedding(self.excluded, weight))
                               if self.excluded is not None and len(self.excluded) else None)

    @property
    def mode(self) -> str:
        """"paper" (the nearest grid pose decides, no tool check) or "clearance"."""
        return "paper" if self.excluded is not None else "clearance"

    def set_ic_obstacles(self, boxes) -> None:
        """The obstacles this episode's IC placed (they replace the last episode's)."""
        self.ic_obstacles = list(boxes)

    @property
    def obstacles(self) -> list:
        return self.static_obstacles + self.ic_obstacles

    def distance(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(distance, index of the nearest allowed pose) for poses (N, 6); NaN rows get inf."""
        poses = np.asarray(poses, float).reshape(-1, 6)
        finite = np.isfinite(poses).all(1)
        d = np.full(len(poses), np.inf)
        idx = np.full(len(poses), -1)
        if finite.any():
            d[finite], idx[finite] = self._tree.query(pose_embedding(poses[finite], self.weight), k=1)
        return d, idx

    def member(self, poses: np.ndarray) -> np.ndarray:
        """(N,) within the threshold of an allowed pose and, in the paper's mode, nearer an
        allowed grid pose than every excluded one (ties admit)."""
        d = self.distance(poses)[0]
        ok = d <= self.threshold
        if self._excluded_tree is not None and ok.any():
            p = np.asarray(poses, float).reshape(-1, 6)[ok]
            d_out, _ = self._excluded_tree.query(pose_embedding(p, self.weight), k=1)
            ok[ok] = d[ok] <= d_out
        return ok

    def tool_clear(self, poses: np.ndarray) -> np.ndarray:
        """(N,) the tool keeps the margin from every obstacle (True without a tool check)."""
        poses = np.asarray(poses, float).reshape(-1, 6)
        ok = np.isfinite(poses).all(1)
        if self.tool_margin is not None and ok.any():
            ok[ok] = tool_clear(poses[ok], self.obstacles, self.tool_margin)
        return ok

    @property
    def follows_branch(self) -> bool:
        """Does the constraint hold the tracked configuration to the roadmap's?"""
        return self.configurations is not None

    def on_branch(self, poses: np.ndarray, q: np.ndarray) -> np.ndarray:
        """(N,) the joint targets q (N, 6) lie within the branch tolerance of the
        configuration of the allowed pose nearest each pose (True without configurations)."""
        poses = np.asarray(poses, float).reshape(-1, 6)
        q = np.asarray(q, float).reshape(-1, 6)
        if len(q) != len(poses):
            raise CBLError(f"{len(q)} joint targets for {len(poses)} predicted poses")
        if self.configurations is None:
            return np.ones(len(poses), bool)
        d, idx = self.distance(poses)
        ok = np.isfinite(d) & np.isfinite(q).all(1)
        step = np.abs(wrap_angle(q[ok] - self.configurations[idx[ok]])).max(1)
        ok[ok] = step <= self.branch_tolerance
        return ok

    def passes(self, poses: np.ndarray, reached: np.ndarray | None = None,
               q: np.ndarray | None = None) -> np.ndarray:
        """(N,) each predicted pose is a member and the tool clears the obstacles there, or,
        given `reached` (N, 6), at the pose the arm reaches while tracking it; given the
        joint targets `q` (N, 6) and a branch check, the arm tracks it in the roadmap's branch."""
        ok = self.member(poses)
        if q is not None and self.configurations is not None and ok.any():
            ok &= self.on_branch(poses, q)
        if self.tool_margin is not None and ok.any():
            tool_at = np.asarray(poses if reached is None else reached, float).reshape(-1, 6)
            if len(tool_at) != len(ok):
                raise CBLError(f"{len(tool_at)} reached poses for {len(ok)} predicted ones")
            ok[ok] = self.tool_clear(tool_at[ok])
        return ok

    def __call__(self, poses: np.ndarray) -> bool:
        """True when every pose of the batch passes (the episode may continue)."""
        return bool(np.all(self.passes(poses)))
