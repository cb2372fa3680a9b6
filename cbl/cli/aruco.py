"""The `cbl aruco ...` parsers and commands: ArUco marker detection, ChArUco camera
calibration and printable markers (bridge/aruco.py, bridge/calibration.py), wired to the CLI."""
from __future__ import annotations

import argparse
import glob
import os
from pathlib import Path

from cbl_core.errors import CBLError

from . import args as a

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
DICT_HELP = "ArUco dictionary (default DICT_4X4_50; e.g. DICT_5X5_100, DICT_APRILTAG_36h11)"


def _id_list(text: str) -> list:
    try:
        ids = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated marker ids, got {text!r}") from None
    if not ids or min(ids) < 0 or len(set(ids)) != len(ids):
        raise argparse.ArgumentTypeError(f"expected distinct non-negative marker ids, got {text!r}")
    return ids


def _add_board(p) -> None:
    p.add_argument("--squares-x", type=a.int_at_least(2), default=7, help="board squares across (default 7)")
    p.add_argument("--squares-y", type=a.int_at_least(2), default=5, help="board squares down (default 5)")
    p.add_argument("--square-length", type=a.positive_float, default=0.04,
                   help="printed side of a chessboard square, metres (default 0.04)")


def add_parsers(sub) -> None:
    ar = sub.add_parser("aruco", help="ArUco perception: detect markers, calibrate the camera, print markers",
                        description="The hardware bridge's camera: marker poses in the camera frame "
                        "(metres, axis-angle), camera intrinsics (K.yaml) from a ChArUco board, and "
                        "printable boards and markers.")
    ar_sub = ar.add_subparsers(dest="aruco_command", metavar="SUBCOMMAND", required=True,
                               parser_class=a.Parser)

    de = ar_sub.add_parser(
        "detect", help="markers in an image and their poses in the camera frame",
        description="Detects the markers of --dict in --image and estimates each one's pose from its "
        "four corners (IPPE, both planar solutions kept; the reported one reprojects best). Prints "
        '{"markers": [{"id", "corners", "rvec", "tvec", ...}]} with --json: corners in pixels, rvec '
        "axis-angle and tvec metres of the marker centre in the camera frame (x right, y down, z "
        "forward). ambiguity_ratio near 1 means the image cannot tell the pose from its mirror image.")
    de.add_argument("--image", required=True, help="the camera image (PNG, JPEG, ...)")
    de.add_argument("--intrinsics", required=True, help="K.yaml from cbl aruco calibrate (OpenCV FileStorage)")
    de.add_argument("--marker-length", type=a.positive_float, default=None,
                    help="printed side of a marker's black square, metres (required unless --markers gives "
                    "the lengths; it then applies to ids M.yaml does not name)")
    de.add_argument("--markers", default=None, help="M.yaml: marker roles, ids and lengths (adds a role to each)")
    de.add_argument("--dict", default=None, help=DICT_HELP + "; M.yaml's when --markers is given")
    de.add_argument("--json", action="store_true", help="print the markers as JSON")
    de.set_defaults(func=cmd_aruco_detect)

    ca = ar_sub.add_parser(
        "calibrate", help="camera intrinsics (K.yaml) from photographs of a ChArUco board",
        description="Finds the ChArUco board in each image of --images, calibrates the camera "
        "(cv2.calibrateCamera) from the views with at least 6 corners and writes the camera matrix "
        "and distortion to --out (OpenCV FileStorage YAML). Take 10 to 20 photographs at the "
        "resolution the robot will use, the board filling the frame at different distances and tilts. "
        "Prints the RMS reprojection error (pixels; under 0.5 is good) and the views used.")
    ca.add_argument("--images", required=True, help="a directory of images or a glob pattern (quote it)")
    ca.add_argument("--out", required=True, help="output K.yaml")
    ca.add_argument("--dict", default="DICT_4X4_50", help=DICT_HELP)
    _add_board(ca)
    ca.add_argument("--marker-length", "--board-marker-length", dest="board_marker_length",
                    type=a.positive_float, default=0.03,
                    help="printed side of the board's markers, metres (default 0.03)")
    ca.add_argument("--json", action="store_true")
    ca.set_defaults(func=cmd_aruco_calibrate)

    bo = ar_sub.add_parser(
        "board", help="printable ChArUco board and marker images",
        description="Writes OUT/board.png (the ChArUco board cbl aruco calibrate expects, same "
        "options) and OUT/marker_<id>.png for each of --markers, each with a white quiet zone. The "
        "PNGs record their scale: print at 100% and check the lengths with a ruler.")
    bo.add_argument("--out", required=True, help="output directory")
    bo.add_argument("--dict", default="DICT_4X4_50", help=DICT_HELP)
    _add_board(bo)
    bo.add_argument("--board-marker-length", type=a.positive_float, default=0.03,
                    help="printed side of the board's markers, metres (default 0.03)")
    bo.add_argument("--markers", type=_id_list, default=[0, 1, 2, 3],
                    help="ids of the single markers (default 0,1,2,3: the four roles of M.yaml)")
    bo.add_argument("--marker-length", type=a.positive_float, default=0.05,
                    help="printed side of a single marker's black square, metres (default 0.05)")
    bo.add_argument("--dpi", type=a.positive_float, default=300.0, help="print resolution (default 300)")
    bo.add_argument("--json", action="store_true")
    bo.set_defaults(func=cmd_aruco_board)


def _read_image(path):
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR) if os.path.isfile(path) else None
    if img is None:
        raise CBLError(f"cannot read image {path} (missing or not an image)")
    return img


def _floats(a) -> list:
    return [float(x) for x in a.ravel()]


def cmd_aruco_detect(args) -> int:
    from bridge.aruco import detect_markers
    from bridge.aruco_files import load_intrinsics, load_markers

    markers = load_markers(args.markers) if args.markers else None
    if args.marker_length is None and markers is None:
        raise CBLError("give --marker-length (metres) or --markers M.yaml")
    dictionary = args.dict or (markers.dictionary if markers else "DICT_4X4_50")
    image = _read_image(args.image)
    K, dist = load_intrinsics(args.intrinsics, image_size=(image.shape[1], image.shape[0]))
    found = detect_markers(image, K, dist, args.marker_length, dictionary,
                           lengths=markers.lengths if markers else None)
    rows = []
    for d in found:
        row = {"id": d.id, "corners": [_floats(c) for c in d.corners], "rvec": _floats(d.rvec),
               "tvec": _floats(d.tvec), "reprojection_error": d.reprojection_error,
               "ambiguity_ratio": d.ambiguity_ratio,
               "alternative": {"rvec": _floats(d.alternative[0]), "tvec": _floats(d.alternative[1]),
                               "reprojection_error": float(d.alternative[2])}}
        if markers:
            row["role"] = markers.role_of(d.id)
        rows.append(row)
    lines = [f"id {r['id']}{' (' + r['role'] + ')' if r.get('role') else ''}: tvec "
             + " ".join(f"{v:+.4f}" for v in r["tvec"]) + " m, rvec " + " ".join(f"{v:+.3f}" for v in r["rvec"])
             + f" rad, reprojection {r['reprojection_error']:.2f} px, ambiguity {r['ambiguity_ratio']:.2f}"
             for r in rows]
    a.print_result({"markers": rows, "image_size": [image.shape[1], image.shape[0]]}, args.json,
           "\n".join(lines) or f"no {dictionary} markers found in {args.image}")
    return 0


def _image_files(spec: str) -> list:
    if os.path.isdir(spec):
        files = sorted(str(p) for p in Path(spec).iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    else:
        files = sorted(f for f in glob.glob(spec) if os.path.isfile(f))
    if not files:
        raise CBLError(f"no images found at {spec}")
    return files


def cmd_aruco_calibrate(args) -> int:
    from bridge.aruco_files import save_intrinsics
    from bridge.calibration import calibrate_views, charuco_views

    files = _image_files(args.images)
    views, size = charuco_views(files, args.dict, args.squares_x, args.squares_y, args.square_length,
                                args.board_marker_length)
    K, dist, rms = calibrate_views(views, size)
    save_intrinsics(args.out, K, dist, size, rms)
    res = {"out": args.out, "rms": rms, "views": len(views), "images": len(files), "image_size": list(size),
           "camera_matrix": [_floats(r) for r in K], "distortion_coefficients": _floats(dist)}
    warn = " (above 1 px: check the board options match the print, and the focus)" if rms > 1.0 else ""
    a.print_result(res, args.json, f"calibrated from {len(views)} of {len(files)} images at {size[0]}x{size[1]}: "
           f"rms {rms:.3f} px{warn}; fx {K[0, 0]:.1f} fy {K[1, 1]:.1f} cx {K[0, 2]:.1f} cy {K[1, 2]:.1f} "
           f"-> {args.out}")
    return 0


def cmd_aruco_board(args) -> int:
    from bridge.calibration import board_images

    res = board_images(args.out, args.dict, args.squares_x, args.squares_y, args.square_length,
                       args.board_marker_length, args.markers, args.marker_length, args.dpi / 0.0254)
    res["markers"] = {str(k): v for k, v in res["markers"].items()}
    a.print_result(res, args.json, f"wrote {res['board']} and {len(res['markers'])} marker(s) in {args.out}; print "
           f"at 100% ({args.dpi:g} dpi): squares {args.square_length * 1000:g} mm, markers "
           f"{args.marker_length * 1000:g} mm")
    return 0
