"""An analytic, vectorised collision model of the UR5 + pusher, for checking many
configurations at once (HAP checks hundreds of thousands; the simulator would need one
scene update per configuration).

The model is the URDF's own geometry (`ur5_model.CAPSULES`), so the two agree:
- against obstacle boxes, each capsule is covered by spheres spaced at most one radius
  apart along its axis, each sphere inflated to sqrt(r^2 + (d/2)^2) so the union of
  spheres contains the capsule: the check is conservative by at most 12% of a radius;
- against itself, capsule axes are compared exactly (segment-segment distance) for every
  pair of links that are not joined by a joint. `base_link` and `upper_arm_link` are
  skipped too: the shoulder's geometry fixes their separation (4 mm) for every q.
`base_link` is never checked against obstacles: it stands on the table by design.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import ur5_kinematics as kin
from .ur5_model import CAPSULES, LINK_NAMES

_LINK_INDEX = {name: i for i, name in enumerate(LINK_NAMES)}
_LINK_INDEX["pusher_link"] = 6  # rigidly on tool0 = wrist_3_link's frame
_ADJACENT = {("base_link", "shoulder_link"), ("shoulder_link", "upper_arm_link"),
             ("upper_arm_link", "forearm_link"), ("forearm_link", "wrist_1_link"),
             ("wrist_1_link", "wrist_2_link"), ("wrist_2_link", "wrist_3_link"),
             ("wrist_3_link", "pusher_link"), ("base_link", "upper_arm_link")}
CHUNK = 2048  # configurations per vectorised batch: larger batches fall out of cache


@dataclass(frozen=True)
class Box:
    """An oriented box obstacle: centre, half extents and rotation (box -> base frame)."""
    name: str
    centre: tuple
    half: tuple
    rot: np.ndarray = field(default_factory=lambda: np.eye(3))

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Distance from points (..., 3) to the box (0 inside)."""
        local = (points - np.asarray(self.centre)) @ np.asarray(self.rot)
        excess = np.maximum(np.abs(local) - np.asarray(self.half), 0.0)
        return np.sqrt(np.sum(excess * excess, axis=-1))

    def to_json(self) -> dict:
        return {"name": self.name, "centre": list(map(float, self.centre)),
                "half": list(map(float, self.half)), "rot": np.asarray(self.rot).tolist()}

    @classmethod
    def from_json(cls, d: dict) -> "Box":
        rot = np.asarray(d.get("rot", np.eye(3)), float)
        centre, half = np.asarray(d["centre"], float), np.asarray(d["half"], float)
        if centre.shape != (3,) or half.shape != (3,) or rot.shape != (3, 3) or not (
                np.isfinite(centre).all() and np.isfinite(half).all() and np.isfinite(rot).all()):
            raise ValueError(f"box {d.get('name')!r}: centre and half need 3 finite numbers, rot 3 x 3")
        return cls(str(d.get("name", "")), tuple(centre), tuple(half), rot)


def _link_frame_offsets() -> np.ndarray:
    """inv(Tx(a_i) Rx(alpha_i)): DH frame i -> the URDF link frame i (on the joint axis)."""
    out = np.tile(np.eye(4), (7, 1, 1))
    for i in range(1, 7):
        a, al = kin.DH_A[i - 1], kin.DH_ALPHA[i - 1]
        T = np.eye(4)
        T[0, 3] = a
        T[1:3, 1:3] = [[np.cos(al), -np.sin(al)], [np.sin(al), np.cos(al)]]
        out[i] = np.linalg.inv(T)
    return out


class UR5CollisionModel:
    def __init__(self, capsules=CAPSULES):
        """`capsules`: the robot's (default) or a part of it, e.g. the arm without the tool."""
        self._offsets = _link_frame_offsets()
        centres, radii, links = [], [], []
        self.segments = []  # (link index, p0, p1, radius, link name)
        for c in capsules:
            li = _LINK_INDEX[c.link]
            p0, p1 = np.asarray(c.p0, float), np.asarray(c.p1, float)
            self.segments.append((li, p0, p1, c.radius, c.link))
            if c.link == "base_link":
                continue
            length = float(np.linalg.norm(p1 - p0))
            n = max(2, int(np.ceil(length / c.radius)) + 1)
            gap = length / (n - 1)
            for t in np.linspace(0.0, 1.0, n):
                centres.append(p0 + (p1 - p0) * t)
                radii.append(np.sqrt(c.radius ** 2 + (gap / 2) ** 2))
                links.append(li)
        order = np.argsort(links, kind="stable")
        self.sphere_local = np.asarray(centres)[order]
        self.sphere_radius = np.asarray(radii)[order]
        self.sphere_link = np.asarray(links)[order]
        self._spheres_by_link = [(li, self.sphere_local[self.sphere_link == li])
                                 for li in np.unique(self.sphere_link)]
        self.self_pairs = [
            (a, b) for a in range(len(self.segments)) for b in range(a + 1, len(self.segments))
            if self.segments[a][4] != self.segments[b][4]
            and (self.segments[a][4], self.segments[b][4]) not in _ADJACENT
            and (self.segments[b][4], self.segments[a][4]) not in _ADJACENT]
        self._seg_link = np.array([seg[0] for seg in self.segments])
        self._seg_p0 = np.array([seg[1] for seg in self.segments])
        self._seg_p1 = np.array([seg[2] for seg in self.segments])
        self._pair_a = np.array([a for a, _ in self.self_pairs])
        self._pair_b = np.array([b for _, b in self.self_pairs])
        self._pair_reach = np.array([self.segments[a][3] + self.segments[b][3] for a, b in self.self_pairs])

    # ------------------------------------------------------------------ geometry
    def link_frames(self, q: np.ndarray) -> np.ndarray:
        """(N, 7, 4, 4): base_link, then the URDF frames of shoulder .. wrist_3 (= tool0)."""
        return kin.fk_all_frames(q) @ self._offsets

    def spheres(self, frames: np.ndarray) -> np.ndarray:
        """Sphere centres (N, S, 3) in the base frame (spheres grouped by link)."""
        parts = [frames[:, li, None, :3, 3] + local @ np.swapaxes(frames[:, li, :3, :3], -1, -2)
                 for li, local in self._spheres_by_link]
        return np.concatenate(parts, axis=1)

    # ------------------------------------------------------------------ queries
    def _clearance_from_frames(self, F: np.ndarray, boxes: list[Box]) -> np.ndarray:
        P = self.spheres(F)
        best = np.full(len(P), np.inf)
        for box in boxes:
            best = np.minimum(best, np.min(box.distance(P) - self.sphere_radius, axis=1))
        return best

    def _hits_from_frames(self, F: np.ndarray, boxes: list[Box], margin: float) -> np.ndarray:
        """Boolean twin of _clearance_from_frames, without square roots (the hot path)."""
        P = self.spheres(F)
        reach2 = (self.sphere_radius + margin) ** 2
        hit = np.zeros(len(P), bool)
        for box in boxes:
            rot = np.asarray(box.rot)
            local = P - np.asarray(box.centre)
            if not np.allclose(rot, np.eye(3)):
                local = local @ rot
            ex = np.abs(local, out=local)
            ex -= np.asarray(box.half)
            np.maximum(ex, 0.0, out=ex)
            hit |= np.any(np.einsum("nsi,nsi->ns", ex, ex) < reach2, axis=1)
        return hit

    def _self_from_frames(self, F: np.ndarray) -> np.ndarray:
        G = F[:, self._seg_link]  # (N, S, 4, 4)
        R, t = G[..., :3, :3], G[..., :3, 3]
        e0 = np.einsum("nsij,sj->nsi", R, self._seg_p0) + t
        e1 = np.einsum("nsij,sj->nsi", R, self._seg_p1) + t
        a, b = self._pair_a, self._pair_b
        d = segment_distance(e0[:, a], e1[:, a], e0[:, b], e1[:, b])  # (N, pairs)
        return np.any(d < self._pair_reach, axis=1)

    def obstacle_clearance(self, q: np.ndarray, boxes: list[Box]) -> np.ndarray:
        """Smallest (distance to a box - sphere radius) per configuration (N,); < 0 collides."""
        q = np.atleast_2d(q)
        out = np.empty(len(q))
        for s in range(0, len(q), CHUNK):
            out[s:s + CHUNK] = self._clearance_from_frames(self.link_frames(q[s:s + CHUNK]), boxes)
        return out

    def self_collision(self, q: np.ndarray) -> np.ndarray:
        q = np.atleast_2d(q)
        out = np.zeros(len(q), bool)
        for s in range(0, len(q), CHUNK):
            out[s:s + CHUNK] = self._self_from_frames(self.link_frames(q[s:s + CHUNK]))
        return out

    def in_collision(self, q: np.ndarray, boxes: list[Box], margin: float = 0.0) -> np.ndarray:
        """(N,) True where the robot touches a box (closer than margin) or itself."""
        q = np.atleast_2d(q)
        out = np.zeros(len(q), bool)
        for s in range(0, len(q), CHUNK):
            F = self.link_frames(q[s:s + CHUNK])
            out[s:s + CHUNK] = self._hits_from_frames(F, boxes, margin) | self._self_from_frames(F)
        return out


def segment_distance(p0, p1, q0, q1) -> np.ndarray:
    """Distance between segments p0-p1 and q0-q1, batched over the leading axis (N, 3)."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a = np.sum(d1 * d1, -1)
    e = np.sum(d2 * d2, -1)
    f = np.sum(d2 * r, -1)
    c = np.sum(d1 * r, -1)
    b = np.sum(d1 * d2, -1)
    denom = a * e - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(denom > 1e-12, np.clip((b * f - c * e) / denom, 0, 1), 0.0)
        t = np.where(e > 1e-12, (b * s + f) / e, 0.0)
        s = np.where(t < 0, np.where(a > 1e-12, np.clip(-c / a, 0, 1), 0.0), s)
        s = np.where(t > 1, np.where(a > 1e-12, np.clip((b - c) / a, 0, 1), 0.0), s)
        # A point for the second segment: the closest point of the first to it.
        s = np.where(e <= 1e-12, np.where(a > 1e-12, np.clip(-c / a, 0, 1), 0.0), s)
    t = np.clip(t, 0, 1)
    diff = (p0 + d1 * s[..., None]) - (q0 + d2 * t[..., None])
    return np.sqrt(np.sum(diff * diff, -1))


# The tool (pusher rod and paddle) as points along its capsule axes, every TOOL_POINT_STEP:
# spheres of the capsule's radius there under-cover the capsule by at most
# step^2 / (8 r) = 0.2 mm, against the 12% of a radius the arm's covering spheres add.
TOOL_POINT_STEP = 0.005


def _tool_points() -> tuple[np.ndarray, np.ndarray]:
    pts, radii = [], []
    for c in CAPSULES:
        if c.link != "pusher_link":
            continue
        p0, p1 = np.asarray(c.p0, float), np.asarray(c.p1, float)
        n = max(2, int(np.ceil(np.linalg.norm(p1 - p0) / TOOL_POINT_STEP)) + 1)
        for t in np.linspace(0.0, 1.0, n):
            pts.append(p0 + (p1 - p0) * t)
            radii.append(c.radius)
    return np.asarray(pts), np.asarray(radii)


TOOL_POINTS, TOOL_RADII = _tool_points()  # in the tool0 frame
# No part of the tool is further than this from tool0's origin: a box further than this
# from tool0 cannot touch the tool, and the point checks skip it (the broad phase).
TOOL_REACH = float(np.max(np.linalg.norm(TOOL_POINTS, axis=1) + TOOL_RADII))


def _tool_points_world(poses: np.ndarray) -> np.ndarray:
    R = kin.axis_angle_to_matrix(poses[:, 3:])  # (N, 3, 3)
    return np.matmul(R, TOOL_POINTS.T).transpose(0, 2, 1) + poses[:, None, :3]  # (N, S, 3)


def _box_excess(P: np.ndarray, box: Box) -> np.ndarray:
    """Per point, its offset outside the box along each box axis (0 inside), in place of
    a copy of P in the box frame."""
    local = P - np.asarray(box.centre)
    rot = np.asarray(box.rot)
    if not np.allclose(rot, np.eye(3)):
        local = local @ rot
    ex = np.abs(local, out=local)
    ex -= np.asarray(box.half)
    return np.maximum(ex, 0.0, out=ex)


def _near(poses: np.ndarray, boxes: list[Box], reach: float) -> list:
    """Per box, the indices of the poses whose tool0 lies within `reach` of it."""
    return [np.flatnonzero(box.distance(poses[:, :3]) < reach) for box in boxes]


def tool_clearance(poses: np.ndarray, boxes: list[Box], horizon: float = 0.1) -> np.ndarray:
    """Smallest distance (m) from the pusher rod and paddle at each tool0 pose (N, 6) to
    the boxes; < 0 where they overlap. The tool is rigid on tool0, so this needs no IK: it
    holds for whichever branch the arm takes. Clearances beyond `horizon` read +inf."""
    poses = np.asarray(poses, float).reshape(-1, 6)
    out = np.full(len(poses), np.inf)
    for box, idx in zip(boxes, _near(poses, boxes, TOOL_REACH + horizon)):
        if len(idx):
            ex = _box_excess(_tool_points_world(poses[idx]), box)
            d = np.min(np.sqrt(np.einsum("nsi,nsi->ns", ex, ex)) - TOOL_RADII, axis=1)
            out[idx] = np.minimum(out[idx], np.where(d <= horizon, d, np.inf))
    return out


def tool_clear(poses: np.ndarray, boxes: list[Box], margin: float = 0.0) -> np.ndarray:
    """(N,) True where the tool at each pose keeps at least `margin` (>= 0) from every box:
    `tool_clearance(...) >= margin` without its square roots (the constraint's hot path)."""
    poses = np.asarray(poses, float).reshape(-1, 6)
    ok = np.ones(len(poses), bool)
    reach2 = (TOOL_RADII + margin) ** 2
    for box, idx in zip(boxes, _near(poses, boxes, TOOL_REACH + margin)):
        if len(idx):
            ex = _box_excess(_tool_points_world(poses[idx]), box)
            ok[idx] &= ~np.any(np.einsum("nsi,nsi->ns", ex, ex) < reach2, axis=1)
    return ok
