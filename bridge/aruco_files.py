"""The bridge's camera files: the intrinsics (K.yaml, OpenCV FileStorage with
`camera_matrix` and `distortion_coefficients`) and the marker roles (M.yaml: which marker
id and length plays the end effector, the base, the obstacle and the object)."""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import cv2
import numpy as np

from cbl_core.atomic import atomic_write_text
from cbl_core.errors import CBLError

from .aruco import get_dictionary, rpy_matrix

ROLES = ("end_effector", "base", "obstacle", "object")


def _read_text(path, what: str) -> str:
    p = Path(path)
    if not p.is_file():
        raise CBLError(f"no such {what} file: {path}")
    try:
        return p.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise CBLError(f"{path}: not a YAML {what} file ({e.__class__.__name__})") from None


def _file_storage(text: str, path, what: str):
    try:
        fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY | cv2.FILE_STORAGE_FORMAT_YAML)
    except (cv2.error, SystemError):  # the bindings wrap parse errors in SystemError
        fs = None
    if fs is None or not fs.isOpened() or not fs.root().isMap():
        raise CBLError(f"{path}: not a YAML {what} file")
    return fs


def _matrix(fs, name):
    node = fs.getNode(name)
    try:
        return node.mat() if node.isMap() else None  # an !!opencv-matrix is a map
    except (cv2.error, SystemError):
        return None


def load_intrinsics(path, image_size=None, with_size: bool = False):
    """(K 3x3, dist) from an OpenCV K.yaml; `image_size` (w, h), if given, must be the calibrated one.

    `with_size`: (K, dist, (w, h)), the size it was calibrated at (image_width and
    image_height, which `cbl aruco calibrate` writes), which K.yaml must then give: a real
    camera is set to that size and checked against it."""
    fs = _file_storage(_read_text(path, "intrinsics"), path, "intrinsics")
    K, dist = _matrix(fs, "camera_matrix"), _matrix(fs, "distortion_coefficients")
    if K is None or K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CBLError(f"{path}: camera_matrix missing or not a 3x3 matrix with positive fx, fy")
    if dist is None or dist.size not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(dist)):
        raise CBLError(f"{path}: distortion_coefficients missing or not 4, 5, 8, 12 or 14 numbers")
    w, h = fs.getNode("image_width").real(), fs.getNode("image_height").real()
    if image_size is not None and w > 0 and (int(w), int(h)) != tuple(image_size):
        raise CBLError(f"{path} was calibrated at {int(w)}x{int(h)} but the image is "
                       f"{image_size[0]}x{image_size[1]}")
    K, dist = K.astype(float), dist.astype(float).reshape(1, -1)
    if not with_size:
        return K, dist
    if not (w > 0 and h > 0 and w == int(w) and h == int(h)):
        raise CBLError(f"{path} does not say the image size it was calibrated at (image_width, "
                       f"image_height): add them, or calibrate again with `cbl aruco calibrate`")
    return K, dist, (int(w), int(h))


def save_intrinsics(path, K, dist, image_size, rms=None) -> None:
    """Write K.yaml (the layout of OpenCV's calibration samples), atomically."""
    fs = cv2.FileStorage(".yaml", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    fs.write("image_width", int(image_size[0]))
    fs.write("image_height", int(image_size[1]))
    fs.write("camera_matrix", np.asarray(K, float).reshape(3, 3))
    fs.write("distortion_coefficients", np.asarray(dist, float).reshape(1, -1))
    if rms is not None:
        fs.write("avg_reprojection_error", float(rms))
    atomic_write_text(path, fs.releaseAndGetString())


def _node_value(node):
    # OpenCV FileStorage as a plain-YAML reader, for a venv without PyYAML.
    if node.isMap():
        return {k: _node_value(node.getNode(k)) for k in node.keys()}
    if node.isSeq():
        return [_node_value(node.at(i)) for i in range(node.size())]
    if node.isString():
        return node.string()
    return int(node.real()) if node.isInt() else node.real() if node.isReal() else None


def _read_yaml(path, what: str):
    text = _read_text(path, what)
    try:
        import yaml
    except ImportError:
        fs = _file_storage(text, path, what)  # the nodes live only as long as fs
        return _node_value(fs.root())
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise CBLError(f"{path}: not a YAML {what} file ({str(e).splitlines()[0]})") from None


@dataclasses.dataclass
class MarkerSpec:
    role: str
    id: int
    length: float
    pose_in_base: np.ndarray | None = None   # 4x4, base marker only


@dataclasses.dataclass
class MarkerSet:
    """M.yaml: which marker plays which role, and the dictionary they come from."""
    roles: dict
    dictionary: str = "DICT_4X4_50"

    @property
    def lengths(self) -> dict:
        return {m.id: m.length for m in self.roles.values()}

    def role_of(self, marker_id: int):
        return next((r for r, m in self.roles.items() if m.id == marker_id), None)


def _pose_in_base(value, path) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float) if isinstance(value, list) else np.zeros(0)
    except (TypeError, ValueError):  # ragged or not numbers
        a = np.zeros(0)
    if a.shape == (6,) and np.all(np.isfinite(a)):
        return rpy_matrix(*a)
    if a.shape == (4, 4) and np.all(np.isfinite(a)) and np.allclose(a[3], [0, 0, 0, 1]):
        if np.allclose(a[:3, :3].T @ a[:3, :3], np.eye(3), atol=1e-4):
            return a
    raise CBLError(f"{path}: base.pose_in_base must be [x, y, z, roll, pitch, yaw] or a rigid 4x4 matrix")


def load_markers(path) -> MarkerSet:
    """Read M.yaml: `end_effector`, `base`, `obstacle`, `object`, each {id, length (m)}; base may
    give pose_in_base (the base frame's identity when left out); optional top-level `dictionary`."""
    doc = _read_yaml(path, "markers")
    if not isinstance(doc, dict):
        raise CBLError(f"{path}: expected a mapping of roles {', '.join(ROLES)}")
    missing = [r for r in ROLES if r not in doc]
    if missing:
        raise CBLError(f"{path}: missing marker role(s) {', '.join(missing)} (need {', '.join(ROLES)})")
    dictionary = str(doc.get("dictionary", "DICT_4X4_50"))
    size = get_dictionary(dictionary).bytesList.shape[0]
    roles = {}
    for role in ROLES:
        m = doc[role]
        if not isinstance(m, dict) or "id" not in m or "length" not in m:
            raise CBLError(f"{path}: {role} needs an id and a length (metres)")
        mid, length = m["id"], m["length"]
        if isinstance(mid, bool) or not isinstance(mid, (int, float)) or not 0 <= mid < size or mid != int(mid):
            raise CBLError(f"{path}: {role}.id must be an integer in [0, {size}) for {dictionary}, got {mid!r}")
        if isinstance(length, bool) or not isinstance(length, (int, float)) or not (0 < length < math.inf):
            raise CBLError(f"{path}: {role}.length must be a positive number of metres, got {length!r}")
        pose = _pose_in_base(m["pose_in_base"], path) if role == "base" and "pose_in_base" in m else None
        roles[role] = MarkerSpec(role, int(mid), float(length), np.eye(4) if role == "base" and pose is None else pose)
    ids = [m.id for m in roles.values()]
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})
        raise CBLError(f"{path}: marker ids must be unique, id {dup[0]} has several roles")
    return MarkerSet(roles, dictionary)
