"""Camera calibration for the ArUco perception: printable ChArUco board and marker images,
and camera intrinsics (K, distortion) from photographs of the board.

Printing: the PNGs carry their scale (PNG pHYs, pixels per metre), so printing them at
100% (no "fit to page") gives squares and markers of the lengths asked for. Measure a
printed marker's black square with a ruler before trusting poses: the pose scales with it.
"""
from __future__ import annotations

import math
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np

from cbl_core.atomic import atomic_write_bytes
from cbl_core.errors import CBLError

from .aruco import get_dictionary

# cv2.calibrateCamera needs several views; 6 ChArUco corners (not on one line) is the least
# from which a view constrains the pose and the intrinsics rather than adding noise.
MIN_VIEWS, MIN_CORNERS = 3, 6
QUIET_CELLS = 2  # white margin around a printed marker, in marker cells (ArUco needs >= 1)


def make_board(dictionary, squares_x: int, squares_y: int, square_length: float, marker_length: float):
    if squares_x < 2 or squares_y < 2:
        raise CBLError(f"a ChArUco board needs at least 2x2 squares, got {squares_x}x{squares_y}")
    if not 0 < marker_length < square_length:
        raise CBLError(f"the board's marker length ({marker_length} m) must be positive and less than "
                       f"its square length ({square_length} m)")
    d = get_dictionary(dictionary)
    needed, available = squares_x * squares_y // 2, d.bytesList.shape[0]
    if needed > available:
        raise CBLError(f"a {squares_x}x{squares_y} board needs {needed} markers; {dictionary} has {available}")
    return cv2.aruco.CharucoBoard((squares_x, squares_y), square_length, marker_length, d)


def _png(image, pixels_per_metre: float) -> bytes:
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise CBLError("could not encode a PNG")
    data = buf.tobytes()
    # A pHYs chunk right after IHDR (8-byte signature + 25-byte IHDR) records the print scale.
    ppm = int(round(pixels_per_metre))
    body = b"pHYs" + struct.pack(">IIB", ppm, ppm, 1)
    chunk = struct.pack(">I", 9) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)
    return data[:33] + chunk + data[33:]


def board_images(out_dir, dictionary="DICT_4X4_50", squares_x=7, squares_y=5, square_length=0.04,
                 marker_length=0.03, markers=(0, 1, 2, 3), single_marker_length=0.05,
                 pixels_per_metre=300 / 0.0254) -> dict:
    """Write OUT/board.png (ChArUco board, `marker_length` its markers) and OUT/marker_<id>.png
    (`single_marker_length` each) with quiet zones, atomically. Returns what was written."""
    board = make_board(dictionary, squares_x, squares_y, square_length, marker_length)
    d = board.getDictionary()
    bad = [m for m in markers if not 0 <= m < d.bytesList.shape[0]]
    if bad:
        raise CBLError(f"marker id {bad[0]} is not in {dictionary} (ids 0..{d.bytesList.shape[0] - 1})")
    if single_marker_length <= 0 or pixels_per_metre <= 0:
        raise CBLError("marker length and print resolution must be positive")
    out = Path(out_dir)
    margin = int(round(square_length / 2 * pixels_per_metre))
    size = (int(round(squares_x * square_length * pixels_per_metre)) + 2 * margin,
            int(round(squares_y * square_length * pixels_per_metre)) + 2 * margin)
    if max(size) > 15000:
        raise CBLError(f"the board image would be {size[0]}x{size[1]} pixels; lower the print resolution")
    written = {"board": str(out / "board.png"), "board_pixels": list(size), "markers": {}}
    atomic_write_bytes(out / "board.png", _png(board.generateImage(size, marginSize=margin), pixels_per_metre))
    cells = d.markerSize + 2
    side = int(round(single_marker_length * pixels_per_metre))
    if side < cells:
        raise CBLError(f"{single_marker_length} m at {pixels_per_metre:.0f} px/m is under {cells} pixels a marker")
    quiet = int(round(QUIET_CELLS * side / cells))
    for m in markers:
        img = cv2.aruco.generateImageMarker(d, int(m), side)
        img = cv2.copyMakeBorder(img, quiet, quiet, quiet, quiet, cv2.BORDER_CONSTANT, value=255)
        path = out / f"marker_{int(m)}.png"
        atomic_write_bytes(path, _png(img, pixels_per_metre))
        written["markers"][int(m)] = str(path)
    written["marker_pixels"] = side
    written["dpi"] = pixels_per_metre * 0.0254
    return written


def _load(image, name):
    if isinstance(image, np.ndarray):
        return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    img = cv2.imread(str(image), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise CBLError(f"cannot read image {name} (missing or not an image)")
    return img


def charuco_views(images, dictionary="DICT_4X4_50", squares_x=7, squares_y=5, square_length=0.04,
                  marker_length=0.03):
    """The board's (object points, image points) in each usable image, and the image size (w, h).

    `images`: paths or arrays. An image is usable with >= MIN_CORNERS corners not on one line.
    """
    board = make_board(dictionary, squares_x, squares_y, square_length, marker_length)
    detector = cv2.aruco.CharucoDetector(board)
    views, size = [], None
    for k, image in enumerate(images):
        name = image if not isinstance(image, np.ndarray) else f"#{k}"
        gray = _load(image, name)
        if size is None:
            size = gray.shape[::-1]
        elif gray.shape[::-1] != size:
            raise CBLError(f"image {name} is {gray.shape[1]}x{gray.shape[0]}, the first was "
                           f"{size[0]}x{size[1]}: calibrate one camera mode at a time")
        corners, ids, _, _ = detector.detectBoard(gray)
        if ids is None or len(ids) < MIN_CORNERS or board.checkCharucoCornersCollinear(ids):
            continue
        obj, img = board.matchImagePoints(corners, ids)
        views.append((obj.astype(np.float32), img.astype(np.float32)))
    return views, size


def calibrate_views(views, image_size):
    """(K, dist, rms pixels) from charuco_views' output."""
    if len(views) < MIN_VIEWS:
        raise CBLError(f"only {len(views)} usable board view(s) (need {MIN_VIEWS} with >= {MIN_CORNERS} "
                       f"corners): photograph the whole board from more angles")
    try:
        rms, K, dist, _, _ = cv2.calibrateCamera([v[0] for v in views], [v[1] for v in views],
                                                 tuple(int(s) for s in image_size), None, None)
    except cv2.error:
        rms = math.nan
    if not np.isfinite(rms) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CBLError("calibration did not converge: check the board parameters match the printed board")
    return K, dist.reshape(1, -1), float(rms)


def calibrate(images, dictionary="DICT_4X4_50", squares_x=7, squares_y=5, square_length=0.04,
              marker_length=0.03):
    """(K, dist, rms, image_size) from images of the ChArUco board (paths or arrays)."""
    views, size = charuco_views(images, dictionary, squares_x, squares_y, square_length, marker_length)
    K, dist, rms = calibrate_views(views, size)
    return K, dist, rms, size
