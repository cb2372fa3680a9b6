"""What the bridge perceives: the scene's bodies in the robot's base frame, from ArUco markers.

`ScenePerception` folds every camera image into per-marker tracks (bridge.aruco's
detection, planar-ambiguity choice and filter), recovers the camera-to-base transform from
the base marker and gives each role's body pose in the base frame with the age of the
image it comes from. Where the markers are glued (each marker's pose on its body) is the
setup's to know: bridge.scenes holds each task's, and the twin glues its markers the same way.
"""
from __future__ import annotations

import numpy as np

from .aruco import MarkerFilter, camera_to_base, detect_markers, invert, make_detector

# Marker ids of the roles, on the twin and in its M.yaml.
MARKER_IDS = {"end_effector": 1, "base": 2, "obstacle": 3, "object": 4}
# The roles without which the bridge may not move: the scene it refines in. The end
# effector's marker checks the calibration (forward kinematics gives the pose) and may be
# hidden by the arm without stopping it.
REQUIRED_ROLES = ("base", "obstacle", "object")


class ScenePerception:
    """`markers`: the MarkerSet of M.yaml; `mounts`: {role: (4x4 of the marker on its body, ...)}."""

    def __init__(self, markers, K, dist, mounts: dict, time_constant: float = 0.05):
        self.markers, self.K, self.dist, self.mounts = markers, np.asarray(K, float), np.asarray(dist, float), mounts
        self.filter = MarkerFilter(time_constant=time_constant)
        self._detector = make_detector(markers.dictionary)

    def update(self, image, stamp: float) -> list:
        """Fold one image in; returns the roles seen in it."""
        if image is None:
            return []
        dets = detect_markers(image, self.K, self.dist, lengths=self.markers.lengths,
                              dictionary=self.markers.dictionary, detector=self._detector)
        tracks = self.filter.update(dets, stamp)
        return [r for r in (self.markers.role_of(t.id) for t in tracks) if r is not None]

    def ages(self, now: float, roles=REQUIRED_ROLES) -> dict:
        """{role: age (s) of its newest image, None if never seen}: what the watchdog checks."""
        out = {}
        for role in roles:
            tr = self.filter.tracks.get(self.markers.roles[role].id)
            out[role] = None if tr is None else tr.age(now)
        return out

    def T_base_cam(self, now: float, max_age: float):
        base = self.filter.get(self.markers.roles["base"].id, now, max_age)
        return None if base is None else camera_to_base(base, self.markers.roles["base"].pose_in_base)

    def bodies(self, now: float, max_age: float) -> dict:
        """{role: 4x4 pose of its body in the base frame} for the roles seen within max_age."""
        T_base_cam = self.T_base_cam(now, max_age)
        if T_base_cam is None:
            return {}
        out = {}
        for role, spec in self.markers.roles.items():
            tr = self.filter.get(spec.id, now, max_age)
            if tr is not None and role in self.mounts:
                out[role] = T_base_cam @ tr.T_cam_marker @ invert(self.mounts[role][0])
        return out
