"""ArUco perception on synthesized camera images (real OpenCV, no mocks): markers and ChArUco
boards are warped into a known pinhole camera at known poses, then detected and compared."""
import dataclasses
import json
import math
import sys

import cv2
import numpy as np
import pytest

from bridge import aruco
from bridge.aruco import (AMBIGUITY_RATIO, MarkerFilter, camera_to_base, detect_markers, marker_in_base,
                          rotation_angle, rpy_matrix)
from bridge.aruco_files import load_intrinsics, load_markers, save_intrinsics
from bridge.calibration import board_images, calibrate
from cbl_core.errors import CBLError
from helpers import assert_one_line_error, run_cli, run_main

W, H = 1280, 720
K = np.array([[950.0, 0.0, 641.3], [0.0, 950.0, 358.7], [0.0, 0.0, 1.0]])
DIST = np.zeros(5)
SS = 4  # supersampling: a camera pixel integrates light over its area, warpPerspective samples points


def grey_frame():
    return np.full((H, W), 128, np.uint8)


def warp_into(frame, texture, tex_corners, world_corners, rvec, tvec):
    """Paint `texture` into `frame` where the planar quad `world_corners` (marker or board frame)
    projects, through K at pose rvec/tvec; rendered at SS x resolution, area-averaged down."""
    q = cv2.projectPoints(world_corners, np.asarray(rvec, float), np.asarray(tvec, float), K, DIST)[0].reshape(-1, 2)
    x0, y0 = np.maximum(np.floor(q.min(0)).astype(int) - 2, 0)
    x1, y1 = np.minimum(np.ceil(q.max(0)).astype(int) + 3, [W, H])
    big = cv2.resize(frame[y0:y1, x0:x1], ((x1 - x0) * SS, (y1 - y0) * SS), interpolation=cv2.INTER_NEAREST)
    q_ss = SS * (q - [x0, y0] + 0.5) - 0.5  # pixel centres of the supersampled grid
    Hm = cv2.getPerspectiveTransform(np.float32(tex_corners), np.float32(q_ss))
    cv2.warpPerspective(texture, Hm, big.shape[1::-1], dst=big, flags=cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_TRANSPARENT)
    frame[y0:y1, x0:x1] = cv2.resize(big, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
    return frame


def render_marker(frame, marker_id, length, rvec, tvec, dictionary="DICT_4X4_50"):
    cells = 6  # a 4x4 marker and its black border
    side = max(120, int(SS * 1.5 * length * K[0, 0] / tvec[2])) // cells * cells
    pad = side // cells  # one cell of white quiet zone
    tex = cv2.copyMakeBorder(cv2.aruco.generateImageMarker(aruco.get_dictionary(dictionary), marker_id, side),
                             pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)
    a, b = -0.5, side + 2 * pad - 0.5  # texture edges, pixel-centre convention
    return warp_into(frame, tex, [[a, a], [b, a], [b, b], [a, b]],
                     aruco.marker_object_points(length * (cells + 2) / cells), rvec, tvec)


def facing(rx, ry, rz):
    """rvec of a marker turned to face the camera (its z towards it), then tilted by rx, ry, rz."""
    R = cv2.Rodrigues(np.array([math.pi, 0.0, 0.0]))[0] @ cv2.Rodrigues(np.array([rx, ry, rz], float))[0]
    return cv2.Rodrigues(R)[0].ravel()


def rot_deg(rvec_a, rvec_b):
    return math.degrees(rotation_angle(cv2.Rodrigues(np.asarray(rvec_a, float))[0],
                                       cv2.Rodrigues(np.asarray(rvec_b, float))[0]))


def one_line(excinfo):
    msg = str(excinfo.value)
    assert msg and "\n" not in msg, msg
    return msg


# ----------------------------------------------------------------------------- detection
@pytest.mark.parametrize("z, t_mm, r_deg", [(0.3, 3.0, 1.0), (0.5, 5.0, 2.0), (1.0, 15.0, 4.0)])
def test_pose_accuracy_of_a_5cm_marker(z, t_mm, r_deg):
    rvec, tvec = facing(0.3, 0.09, 0.2), np.array([0.05, -0.03, z])
    found = detect_markers(render_marker(grey_frame(), 7, 0.05, rvec, tvec), K, DIST, 0.05)
    assert [d.id for d in found] == [7]
    d = found[0]
    t_err, r_err = 1000 * np.linalg.norm(d.tvec - tvec), rot_deg(d.rvec, rvec)
    print(f"z {z} m: tvec error {t_err:.2f} mm, rotation error {r_err:.2f} deg, "
          f"reprojection {d.reprojection_error:.3f} px, ambiguity ratio {d.ambiguity_ratio:.2f}")
    assert t_err < t_mm and r_err < r_deg
    assert d.corners.shape == (4, 2) and d.reprojection_error <= d.alternative[2]
    assert 0 <= d.ambiguity_ratio <= 1


def test_lengths_per_id_and_unknown_markers_left_out():
    frame = render_marker(grey_frame(), 1, 0.08, facing(0.2, 0, 0), np.array([-0.12, 0.0, 0.6]))
    frame = render_marker(frame, 4, 0.04, facing(-0.2, 0.1, 0), np.array([0.12, 0.02, 0.6]))
    both = detect_markers(frame, K, DIST, 0.04, lengths={1: 0.08})
    assert [d.id for d in both] == [1, 4]
    assert all(abs(d.tvec[2] - 0.6) < 0.005 for d in both)  # each pose at its own scale
    only = detect_markers(frame, K, DIST, None, lengths={1: 0.08})
    assert [d.id for d in only] == [1]
    with pytest.raises(CBLError) as e:
        detect_markers(frame, K, DIST, 0.05, dictionary="DICT_9X9_7")
    assert "unknown ArUco dictionary" in one_line(e)


# ----------------------------------------------------------------------------- ambiguity, filter
def test_ambiguous_pose_follows_the_track():
    """Nearly fronto-parallel and far: IPPE's two solutions reproject about equally well."""
    rvec, tvec = facing(0.1, 0.0, 0.3), np.array([0.0, 0.0, 1.5])
    (d,) = detect_markers(render_marker(grey_frame(), 3, 0.05, rvec, tvec), K, DIST, 0.05)
    assert d.ambiguity_ratio >= AMBIGUITY_RATIO
    errs = rot_deg(d.rvec, rvec), rot_deg(d.alternative[0], rvec)
    assert max(errs) > 5  # the two solutions are different poses
    swapped = dataclasses.replace(d, rvec=d.alternative[0], tvec=d.alternative[1],
                                  reprojection_error=d.alternative[2],
                                  alternative=(d.rvec, d.tvec, d.reprojection_error))
    for det in (d, swapped):  # whichever IPPE ranks first, the track decides
        f = MarkerFilter(time_constant=0.0)
        f.seed(3, rvec, tvec, stamp=0.0)
        (tr,) = f.update([det], stamp=0.033)
        assert tr.last_decision == "agreement"
        assert rot_deg(tr.rvec, rvec) == pytest.approx(min(errs), abs=1e-6)
        assert rot_deg(tr.rvec, rvec) < 3
    f = MarkerFilter(time_constant=0.0)  # no track yet: the reprojection error decides
    (tr,) = f.update([swapped], stamp=0.0)
    assert rot_deg(tr.rvec, swapped.rvec) < 1e-6


def test_orientation_flip_rejected_then_accepted_when_it_persists():
    rvec, tvec = facing(0.25, 0.0, 0.3), np.array([0.0, 0.0, 1.0])
    (d,) = detect_markers(render_marker(grey_frame(), 3, 0.05, rvec, tvec), K, DIST, 0.05)
    assert rot_deg(d.rvec, rvec) < 3 and rot_deg(d.alternative[0], rvec) > 25
    # The flipped solution ranked first, as if the image clearly preferred it.
    flipped = dataclasses.replace(d, rvec=d.alternative[0], tvec=d.alternative[1], ambiguity_ratio=0.1,
                                  alternative=(d.rvec, d.tvec, d.reprojection_error))
    f = MarkerFilter(time_constant=0.05, jump_after=3)
    f.seed(3, rvec, tvec, stamp=0.0)
    (tr,) = f.update([flipped], stamp=0.033)
    assert tr.last_decision == "flip-rejected" and tr.flips_rejected == 1
    assert rot_deg(tr.rvec, rvec) < 3
    (tr,) = f.update([d], stamp=0.066)  # an agreeing image resets the count
    assert tr.last_decision == "best" and tr.contradictions == 0
    for k in range(3):  # three flips in a row: the track, not the image, is taken to be wrong
        (tr,) = f.update([flipped], stamp=0.1 + 0.033 * k)
    assert tr.last_decision == "reseeded" and tr.flips_rejected == 3
    assert rot_deg(tr.rvec, flipped.rvec) < 1e-6


def test_filter_smooths_stamps_and_ages():
    f = MarkerFilter(time_constant=0.1)
    rv = facing(0.2, 0.1, 0.0)
    f.seed(5, rv, [0.0, 0.0, 0.5], stamp=10.0)
    moved = aruco.MarkerDetection(5, np.zeros((4, 2)), facing(0.3, 0.1, 0.0), np.array([0.01, 0.0, 0.5]), 0.1,
                                  (facing(-0.2, 0.1, 0.0), np.array([0.01, 0.0, 0.5]), 0.5), 0.2)
    (tr,) = f.update([moved], stamp=10.1)  # dt = time constant: 1 - 1/e of the way
    frac = 1 - math.exp(-1)
    assert tr.t[0] == pytest.approx(0.01 * frac)
    assert rot_deg(tr.rvec, rv) == pytest.approx(rot_deg(moved.rvec, rv) * frac, rel=1e-3)
    assert tr.age(10.6) == pytest.approx(0.5)
    assert f.get(5, now=10.6, max_age=1.0) is tr
    assert f.get(5, now=10.6, max_age=0.2) is None and f.get(99, now=10.6, max_age=1.0) is None
    before = tr.t.copy()
    f.update([moved], stamp=10.05)  # an older image than the track's changes nothing
    assert np.array_equal(tr.t, before) and tr.stamp == 10.1
    (tr,) = f.update([moved], stamp=20.0)  # long unseen: re-seeded, not smoothed
    assert tr.last_decision == "seeded" and tr.t[0] == pytest.approx(0.01)


# ----------------------------------------------------------------------------- robot base
def look_at(eye, target):
    """T_base_cam of a camera at `eye` looking at `target` (OpenCV camera axes)."""
    z = np.subtract(target, eye) / np.linalg.norm(np.subtract(target, eye))
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = eye
    return T


def test_camera_to_base_recovers_the_camera_pose():
    T_base_cam = look_at([0.45, -0.45, 0.55], [0.45, 0.05, 0.0])
    T_base_marker = rpy_matrix(0.4, 0.0, 0.0, 0.0, 0.0, math.pi / 2)  # flat on the table, face up
    T_base_object = rpy_matrix(0.5, 0.12, 0.0, 0.0, 0.0, 0.3)
    T_cam = {name: aruco.invert(T_base_cam) @ T for name, T in (("base", T_base_marker), ("obj", T_base_object))}

    v = aruco.pose_vector(T_cam["base"])
    exact = aruco.MarkerDetection(1, np.zeros((4, 2)), v[3:], v[:3], 0.0, (v[3:], v[:3], 0.0), 1.0)
    assert np.allclose(camera_to_base(exact, T_base_marker), T_base_cam, atol=1e-9)

    frame = grey_frame()
    for mid, length, T in ((1, 0.10, T_cam["base"]), (3, 0.05, T_cam["obj"])):
        v = aruco.pose_vector(T)
        render_marker(frame, mid, length, v[3:], v[:3])
    found = {d.id: d for d in detect_markers(frame, K, DIST, None, lengths={1: 0.10, 3: 0.05})}
    est = camera_to_base(found[1], T_base_marker)
    pos_err, rot_err = np.linalg.norm(est[:3, 3] - T_base_cam[:3, 3]), rotation_angle(est[:3, :3], T_base_cam[:3, :3])
    obj_err = np.linalg.norm(marker_in_base(est, found[3])[:3, 3] - T_base_object[:3, 3])
    print(f"camera position {1000 * pos_err:.1f} mm, rotation {math.degrees(rot_err):.2f} deg; "
          f"object in base {1000 * obj_err:.1f} mm")
    assert pos_err < 0.015 and math.degrees(rot_err) < 1.5 and obj_err < 0.01


# ----------------------------------------------------------------------------- files
def test_intrinsics_round_trip_and_bad_files(tmp_path):
    dist = np.array([[0.1, -0.2, 0.001, 0.002, 0.05]])
    save_intrinsics(tmp_path / "K.yaml", K, dist, (W, H), rms=0.21)
    K2, d2 = load_intrinsics(tmp_path / "K.yaml", image_size=(W, H))
    assert np.allclose(K2, K) and np.allclose(d2, dist)
    assert not list(tmp_path.glob("*.partial"))
    with pytest.raises(CBLError) as e:
        load_intrinsics(tmp_path / "K.yaml", image_size=(640, 480))
    assert "1280x720" in one_line(e)
    matrix = b"%%YAML:1.0\ncamera_matrix: !!opencv-matrix\n  rows: %d\n  cols: %d\n  dt: d\n  data: [%s]\n"
    bad = {"missing.yaml": None, "binary.yaml": b"\x89PNG\r\n\x1a\n\x00\xff\xfe",
           "garbage.yaml": b"camera_matrix: [1, 2", "list.yaml": b"camera_matrix: [1, 2, 3]\n",
           "no_dist.yaml": matrix % (3, 3, b"1, 0, 0, 0, 1, 0, 0, 0, 1"), "2x2.yaml": matrix % (2, 2, b"1, 0, 0, 1")}
    for name, data in bad.items():
        if data is not None:
            (tmp_path / name).write_bytes(data)
        with pytest.raises(CBLError) as e:
            load_intrinsics(tmp_path / name)
        one_line(e)


M_YAML = """dictionary: DICT_4X4_50
end_effector: {id: 0, length: 0.05}
base: {id: 1, length: 0.1, pose_in_base: [0.4, 0.0, 0.0, 0.0, 0.0, 1.5707963]}
obstacle: {id: 2, length: 0.05}
object: {id: 3, length: 0.04}
"""


def test_markers_yaml(tmp_path):
    (tmp_path / "M.yaml").write_text(M_YAML)
    m = load_markers(tmp_path / "M.yaml")
    assert m.lengths == {0: 0.05, 1: 0.1, 2: 0.05, 3: 0.04} and m.role_of(3) == "object"
    assert np.allclose(m.roles["base"].pose_in_base, rpy_matrix(0.4, 0, 0, 0, 0, 1.5707963))
    matrix = np.round(rpy_matrix(0.1, 0.2, 0.0, 0.0, 0.0, 0.5), 12).tolist()
    (tmp_path / "M4.yaml").write_text(M_YAML.replace("[0.4, 0.0, 0.0, 0.0, 0.0, 1.5707963]", json.dumps(matrix)))
    assert np.allclose(load_markers(tmp_path / "M4.yaml").roles["base"].pose_in_base, matrix)
    bad = {"duplicate": M_YAML.replace("{id: 2,", "{id: 0,"), "negative": M_YAML.replace("0.04", "-0.04"),
           "missing": M_YAML.replace("obstacle: {id: 2, length: 0.05}\n", ""),
           "pose": M_YAML.replace("1.5707963]", "1.5707963, 7]"), "yaml": "base: [1, 2\n",
           "dict": M_YAML.replace("DICT_4X4_50", "DICT_4X4_51"), "id": M_YAML.replace("{id: 3,", "{id: 50,")}
    for name, text in bad.items():
        (tmp_path / f"{name}.yaml").write_text(text)
        with pytest.raises(CBLError) as e:
            load_markers(tmp_path / f"{name}.yaml")
        one_line(e)
    with pytest.raises(CBLError):
        load_markers(tmp_path / "absent.yaml")


def test_markers_yaml_without_pyyaml(tmp_path, monkeypatch):
    (tmp_path / "M.yaml").write_text(M_YAML)
    monkeypatch.setitem(sys.modules, "yaml", None)  # import yaml now fails: OpenCV FileStorage reads it
    m = load_markers(tmp_path / "M.yaml")
    assert m.lengths == {0: 0.05, 1: 0.1, 2: 0.05, 3: 0.04} and m.dictionary == "DICT_4X4_50"
    assert np.allclose(m.roles["base"].pose_in_base, rpy_matrix(0.4, 0, 0, 0, 0, 1.5707963))
    (tmp_path / "bad.yaml").write_text("base: [1, 2\n")
    with pytest.raises(CBLError) as e:
        load_markers(tmp_path / "bad.yaml")
    one_line(e)


# ----------------------------------------------------------------------------- calibration
SX, SY, SQUARE, BOARD_MARKER, PPM = 7, 5, 0.04, 0.03, 2500.0


@pytest.fixture(scope="module")
def board_views(tmp_path_factory):
    """Eight views of the printable board written by board_images, as 1280x720 images."""
    out = tmp_path_factory.mktemp("board")
    written = board_images(out, "DICT_4X4_50", SX, SY, SQUARE, BOARD_MARKER, markers=[0, 1], pixels_per_metre=PPM)
    tex = cv2.imread(written["board"], cv2.IMREAD_GRAYSCALE)
    m = SQUARE / 2 * PPM  # the board's margin
    bw, bh = SX * SQUARE, SY * SQUARE
    tex_corners = [[m - 0.5, m - 0.5], [m + bw * PPM - 0.5, m - 0.5], [m + bw * PPM - 0.5, m + bh * PPM - 0.5],
                   [m - 0.5, m + bh * PPM - 0.5]]
    quad = np.array([[0, 0, 0], [bw, 0, 0], [bw, bh, 0], [0, bh, 0]], float)
    views = []
    for k, (ax, ay) in enumerate([(0, 0), (0.4, 0), (-0.4, 0), (0, 0.4), (0, -0.4), (0.3, 0.3), (-0.3, 0.3),
                                  (0.3, -0.35)]):
        R = cv2.Rodrigues(np.array([ax, ay, 0.1 * k]))[0]
        tvec = np.array([0.03 * (k % 3 - 1), 0.02 * (k % 2), 0.45 + 0.04 * k]) - R @ [bw / 2, bh / 2, 0]
        views.append(warp_into(grey_frame(), tex, tex_corners, quad, cv2.Rodrigues(R)[0], tvec))
    return written, views


def test_board_images_written(board_views):
    written, _ = board_views
    for mid, path in written["markers"].items():
        img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
        corners, ids, _ = aruco.make_detector("DICT_4X4_50").detectMarkers(img)
        assert ids is not None and ids.ravel().tolist() == [mid]
        assert img.shape[0] > written["marker_pixels"]  # the quiet zone


def test_calibrate_recovers_the_focal_length(board_views):
    _, views = board_views
    K_est, dist, rms, size = calibrate(views, "DICT_4X4_50", SX, SY, SQUARE, BOARD_MARKER)
    print(f"fx {K_est[0, 0]:.1f} fy {K_est[1, 1]:.1f} (true {K[0, 0]:.1f}), rms {rms:.3f} px")
    assert size == (W, H) and rms < 0.5
    assert K_est[0, 0] == pytest.approx(K[0, 0], rel=0.02) and K_est[1, 1] == pytest.approx(K[1, 1], rel=0.02)
    with pytest.raises(CBLError) as e:
        calibrate(views[:2] + [grey_frame()], "DICT_4X4_50", SX, SY, SQUARE, BOARD_MARKER)
    assert "only 2 usable" in one_line(e)


# ----------------------------------------------------------------------------- CLI
def test_cli_detect_contract(tmp_path):
    rvec, tvec = facing(0.3, 0.1, 0.0), np.array([0.02, 0.01, 0.5])
    cv2.imwrite(str(tmp_path / "frame.png"), render_marker(grey_frame(), 7, 0.05, rvec, tvec))
    save_intrinsics(tmp_path / "K.yaml", K, DIST, (W, H))
    rc, out, err = run_cli("aruco", "detect", "--image", str(tmp_path / "frame.png"), "--intrinsics",
                           str(tmp_path / "K.yaml"), "--marker-length", "0.05", "--dict", "DICT_4X4_50", "--json")
    assert rc == 0, err
    (m,) = json.loads(out)["markers"]
    assert {"id", "corners", "rvec", "tvec"} <= set(m) and m["id"] == 7
    assert np.array(m["corners"]).shape == (4, 2) and all(isinstance(v, float) for v in m["rvec"] + m["tvec"])
    assert np.linalg.norm(np.array(m["tvec"]) - tvec) < 0.005 and rot_deg(m["rvec"], rvec) < 2
    rc, out, err = run_main("aruco", "detect", "--image", str(tmp_path / "nope.png"), "--intrinsics",
                            str(tmp_path / "K.yaml"), "--marker-length", "0.05", "--json")
    assert_one_line_error(rc, err)
    assert "nope.png" in err


def test_cli_calibrate_and_board(tmp_path, board_views):
    _, views = board_views
    for k, v in enumerate(views):
        cv2.imwrite(str(tmp_path / f"view{k}.png"), v)
    rc, out, err = run_cli("aruco", "calibrate", "--images", str(tmp_path), "--out", str(tmp_path / "K.yaml"),
                           "--squares-x", str(SX), "--squares-y", str(SY), "--square-length", str(SQUARE),
                           "--marker-length", str(BOARD_MARKER), "--json")
    assert rc == 0, err
    res = json.loads(out)
    assert res["views"] == 8 and res["rms"] < 0.5
    assert load_intrinsics(tmp_path / "K.yaml", (W, H))[0][0, 0] == pytest.approx(K[0, 0], rel=0.02)
    rc, out, err = run_main("aruco", "calibrate", "--images", str(tmp_path / "none*.png"), "--out",
                            str(tmp_path / "K2.yaml"))
    assert_one_line_error(rc, err)
    rc, out, err = run_cli("aruco", "board", "--out", str(tmp_path / "print"), "--markers", "0,5", "--dpi", "150")
    assert rc == 0, err
    assert sorted(p.name for p in (tmp_path / "print").iterdir()) == ["board.png", "marker_0.png", "marker_5.png"]


@pytest.mark.parametrize("sub", [[], ["detect"], ["calibrate"], ["board"]])
def test_aruco_help(sub, capsys):
    from cbl.cli import main

    with pytest.raises(SystemExit) as e:
        main(["aruco", *sub, "--help"])
    assert e.value.code == 0 and "usage: cbl aruco" in capsys.readouterr().out
