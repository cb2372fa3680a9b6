"""ArUco perception for the hardware bridge: marker detection and pose (OpenCV's
ArucoDetector and IPPE), the planar-ambiguity choice, a per-marker filter over time, the
camera-to-robot-base transform. The files they read (K.yaml, M.yaml) are in
`bridge.aruco_files`.

Frames: a marker's frame has its origin at the marker centre, x to the right, y up and z
out of the printed face (OpenCV's IPPE_SQUARE convention); the camera frame is OpenCV's
(x right, y down, z along the optical axis). Poses are 4x4 homogeneous matrices `T_a_b`
(b expressed in a) or rvec/tvec pairs: metres and axis-angle radians, as the UR controller.
"""
from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from cbl_core.errors import CBLError

# IPPE returns its two solutions sorted by reprojection error. When the better one
# reprojects at least 1/0.6 = 1.7x better than the other, the image itself decides; above
# this ratio the difference is within sub-pixel corner noise (typical of small, distant or
# nearly fronto-parallel markers) and the track's current estimate decides instead.
AMBIGUITY_RATIO = 0.6
# The two IPPE solutions are mirror images about the line of sight, about 2x the tilt
# apart; a real marker seldom turns 20 degrees between two frames, a flip usually does.
FLIP_ANGLE_DEG = 20.0
DICTIONARIES = tuple(n for n in dir(cv2.aruco) if n.startswith("DICT_"))


# ----------------------------------------------------------------------------- poses
def pose_matrix(rvec, tvec) -> np.ndarray:
    """4x4 T from an axis-angle rvec and a translation."""
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, float).reshape(3))[0]
    T[:3, 3] = np.asarray(tvec, float).reshape(3)
    return T


def pose_vector(T) -> np.ndarray:
    """[x, y, z, rx, ry, rz] (metres, axis-angle) of a 4x4 T: the UR controller's pose form."""
    T = np.asarray(T, float)
    return np.concatenate([T[:3, 3], cv2.Rodrigues(T[:3, :3])[0].ravel()])


def invert(T) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    Ti = np.eye(4)
    Ti[:3, :3], Ti[:3, 3] = R.T, -R.T @ t
    return Ti


def rpy_matrix(x, y, z, roll, pitch, yaw) -> np.ndarray:
    """4x4 T from a position and roll, pitch, yaw (rad): R = Rz(yaw) Ry(pitch) Rx(roll), as ROS."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    T = np.eye(4)
    T[:3, :3] = [[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                 [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                 [-sp, cp * sr, cp * cr]]
    T[:3, 3] = x, y, z
    return T


def rotation_angle(R1, R2) -> float:
    """Geodesic distance between two rotation matrices (rad)."""
    return float(np.linalg.norm(cv2.Rodrigues(np.asarray(R1, float).T @ np.asarray(R2, float))[0]))


def _interpolate_rotation(R1, R2, alpha: float) -> np.ndarray:
    # Geodesic interpolation R1 exp(alpha log(R1^T R2)): the same curve as quaternion slerp.
    step = cv2.Rodrigues(R1.T @ R2)[0] * alpha
    return R1 @ cv2.Rodrigues(step)[0]


# ----------------------------------------------------------------------------- detection
def get_dictionary(name: str):
    key = name.upper() if name.upper().startswith("DICT_") else "DICT_" + name.upper()
    if key not in DICTIONARIES:
        raise CBLError(f"unknown ArUco dictionary {name!r}; e.g. DICT_4X4_50, DICT_5X5_100, DICT_6X6_250, "
                       f"DICT_APRILTAG_36h11 ({len(DICTIONARIES)} in cv2.aruco)")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, key))


def marker_object_points(length: float) -> np.ndarray:
    """The marker's corners in its own frame, in the order ArucoDetector and IPPE_SQUARE use."""
    h = length / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


@dataclasses.dataclass
class MarkerDetection:
    """One marker in one image: the IPPE solution with the lower reprojection error and the other."""
    id: int
    corners: np.ndarray              # 4x2 pixels, clockwise from the marker's top-left corner
    rvec: np.ndarray                 # camera frame, axis-angle
    tvec: np.ndarray                 # camera frame, metres
    reprojection_error: float        # RMS pixels
    alternative: tuple               # (rvec, tvec, reprojection_error) of IPPE's other solution
    ambiguity_ratio: float           # reprojection_error / alternative error: near 1 is ambiguous

    @property
    def T_cam_marker(self) -> np.ndarray:
        return pose_matrix(self.rvec, self.tvec)


def make_detector(dictionary: str = "DICT_4X4_50"):
    params = cv2.aruco.DetectorParameters()
    # Sub-pixel corners: pose accuracy (and the IPPE error ratio) depends on them.
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return cv2.aruco.ArucoDetector(get_dictionary(dictionary), params)


def detect_markers(image, K, dist, marker_length=None, dictionary="DICT_4X4_50", lengths=None,
                   detector=None) -> list:
    """Markers of `dictionary` in `image` (BGR or grey) with their poses in the camera frame.

    `lengths` ({id: metres}) overrides `marker_length` per id; a marker with no length (not
    in `lengths` and `marker_length` None) is not one of ours and is left out. Sorted by id.
    """
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    detector = detector or make_detector(dictionary)
    corners, ids, _ = detector.detectMarkers(gray)
    K, dist = np.asarray(K, float), np.asarray(dist, float).ravel()
    out = []
    for c, i in zip(corners, [] if ids is None else ids.ravel()):
        length = (lengths or {}).get(int(i), marker_length)
        if length is None:
            continue
        c = c.reshape(4, 2).astype(float)
        try:
            n, rvecs, tvecs, errs = cv2.solvePnPGeneric(marker_object_points(length), c, K, dist,
                                                        flags=cv2.SOLVEPNP_IPPE_SQUARE)
        except cv2.error:  # degenerate corners (a sliver of a marker): no pose to give
            continue
        if n < 1:
            continue
        sols = sorted(zip((float(e) for e in np.ravel(errs)), rvecs, tvecs), key=lambda s: s[0])
        best, alt = sols[0], sols[-1]
        ratio = best[0] / alt[0] if alt[0] > 0 else 1.0
        out.append(MarkerDetection(int(i), c, best[1].ravel(), best[2].ravel(), best[0],
                                   (alt[1].ravel(), alt[2].ravel(), alt[0]), float(ratio)))
    return sorted(out, key=lambda d: d.id)


# ----------------------------------------------------------------------------- filtering
@dataclasses.dataclass
class MarkerTrack:
    """A marker's filtered pose in the camera frame, stamped with the capture time it stands for."""
    id: int
    R: np.ndarray
    t: np.ndarray
    stamp: float                     # capture time of the last accepted image (s)
    reprojection_error: float = 0.0
    updates: int = 1
    flips_rejected: int = 0
    contradictions: int = 0          # consecutive images that disagreed with the track
    last_decision: str = "seeded"    # seeded | best | agreement | flip-rejected | outlier | reseeded

    def age(self, now: float) -> float:
        return now - self.stamp

    @property
    def rvec(self) -> np.ndarray:
        return cv2.Rodrigues(self.R)[0].ravel()

    @property
    def tvec(self) -> np.ndarray:
        return self.t.copy()

    @property
    def T_cam_marker(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.t
        return T


def choose_solution(detection: MarkerDetection, R_ref=None, ratio_threshold: float = AMBIGUITY_RATIO):
    """(rvec, tvec, error, used_alternative): the image decides when it can, else `R_ref` does."""
    best = (detection.rvec, detection.tvec, detection.reprojection_error)
    if R_ref is None or detection.ambiguity_ratio < ratio_threshold:
        return (*best, False)
    d_best = rotation_angle(R_ref, cv2.Rodrigues(best[0])[0])
    d_alt = rotation_angle(R_ref, cv2.Rodrigues(detection.alternative[0])[0])
    return (*detection.alternative, True) if d_alt < d_best else (*best, False)


class MarkerFilter:
    """Per marker id: planar-ambiguity resolution, flip rejection and exponential smoothing.

    `time_constant` (s) sets the smoothing: an image taken dt after the track's moves it by
    1 - exp(-dt / time_constant) of the way to the measurement (0: no smoothing). A track
    older than `reset_after` seconds no longer constrains and is re-seeded; `jump_after`
    consecutive contradicting images mean the track was wrong (or the marker was moved by
    hand) and re-seed it too.
    """

    def __init__(self, time_constant: float = 0.05, ratio_threshold: float = AMBIGUITY_RATIO,
                 flip_angle_deg: float = FLIP_ANGLE_DEG, reset_after: float = 1.0, jump_after: int = 3):
        self.time_constant, self.ratio_threshold = time_constant, ratio_threshold
        self.flip_angle = math.radians(flip_angle_deg)
        self.reset_after, self.jump_after = reset_after, jump_after
        self.tracks: dict = {}

    def seed(self, marker_id: int, rvec, tvec, stamp: float) -> MarkerTrack:
        """Start (or restart) a track at a known pose, e.g. the gripper's from forward kinematics."""
        tr = MarkerTrack(int(marker_id), cv2.Rodrigues(np.asarray(rvec, float).reshape(3))[0],
                         np.asarray(tvec, float).reshape(3).copy(), float(stamp))
        self.tracks[tr.id] = tr
        return tr

    def update(self, detections, stamp: float) -> list:
        """Fold one image's detections (captured at `stamp`, s) in; returns the tracks they touched."""
        return [self._update(d, float(stamp)) for d in detections]

    def _update(self, det: MarkerDetection, stamp: float) -> MarkerTrack:
        tr = self.tracks.get(det.id)
        if tr is not None and stamp <= tr.stamp:
            return tr  # an older image than the track's: nothing new in it
        if tr is None or tr.age(stamp) > self.reset_after:
            tr = self.seed(det.id, det.rvec, det.tvec, stamp)
            tr.reprojection_error = det.reprojection_error
            return tr
        rvec, tvec, err, used_alt = choose_solution(det, tr.R, self.ratio_threshold)
        R = cv2.Rodrigues(rvec)[0]
        decision = "agreement" if det.ambiguity_ratio >= self.ratio_threshold else "best"
        if rotation_angle(tr.R, R) > self.flip_angle:
            tr.contradictions += 1
            other = det.alternative if not used_alt else (det.rvec, det.tvec, det.reprojection_error)
            R_other = cv2.Rodrigues(other[0])[0]
            if tr.contradictions >= self.jump_after:
                kept = tr.flips_rejected
                tr = self.seed(det.id, rvec, tvec, stamp)
                tr.flips_rejected, tr.last_decision, tr.reprojection_error = kept, "reseeded", err
                return tr
            if rotation_angle(tr.R, R_other) > self.flip_angle:
                tr.last_decision = "outlier"
                return tr
            (rvec, tvec, err), R, decision = other, R_other, "flip-rejected"
            tr.flips_rejected += 1
        else:
            tr.contradictions = 0
        dt = stamp - tr.stamp
        alpha = 1.0 if self.time_constant <= 0 else 1.0 - math.exp(-dt / self.time_constant)
        tr.t = tr.t + alpha * (np.asarray(tvec, float).ravel() - tr.t)
        tr.R = _interpolate_rotation(tr.R, R, alpha)
        tr.stamp, tr.reprojection_error, tr.last_decision = stamp, err, decision
        tr.updates += 1
        return tr

    def get(self, marker_id: int, now: float, max_age: float):
        """The track of `marker_id`, or None when unseen or its last image is older than max_age."""
        tr = self.tracks.get(int(marker_id))
        return None if tr is None or tr.age(now) > max_age else tr


# ----------------------------------------------------------------------------- robot base
def _T(pose) -> np.ndarray:
    if isinstance(pose, np.ndarray) and pose.shape == (4, 4):
        return pose
    return pose.T_cam_marker


def camera_to_base(base_detection, base_marker_in_base) -> np.ndarray:
    """T_base_cam from the base marker's pose in the camera (a detection, a track or a 4x4) and
    its known pose on the robot base: T_base_cam = T_base_marker inv(T_cam_marker)."""
    return np.asarray(base_marker_in_base, float) @ invert(_T(base_detection))


def marker_in_base(T_base_cam, detection) -> np.ndarray:
    """A marker's pose (a detection, a track or a camera-frame 4x4) in the robot base frame."""
    return np.asarray(T_base_cam, float) @ _T(detection)
