"""The bridge's cameras (bridge.camera): OpenCVCamera on a fake VideoCapture, and the
camera stream of `cbl ursim` (cbl.ursim.camera_server) read by StreamCamera, from a fake
source and from the twin plant, in this process and in the camera's own process."""
from __future__ import annotations

import socket
import threading
import time

import cv2
import numpy as np
import pytest

from bridge.aruco_files import load_intrinsics, save_intrinsics
from bridge.camera import FRAME_REQUEST, HELLO_LENGTH, OpenCVCamera, StreamCamera
from cbl.ursim.camera_server import CameraServer
from cbl_core.errors import CBLError
from tests.helpers import free_port

HOST = "127.0.0.5"
K = np.array([[900.0, 0, 320], [0, 900.0, 240], [0, 0, 1]])
DIST = np.zeros(5)


class FakeCapture:
    """A VideoCapture that makes a frame every `period` s: pixel (0, 0) holds the frame's
    number; `grabbed[n]` is when grab() of frame n returned."""

    def __init__(self, size=(640, 480), period=0.005):
        self.size, self.period = size, period
        self.props, self.grabbed, self.released = {}, {}, False
        self.n = 0

    def isOpened(self):
        return True

    def set(self, prop, value):
        self.props[prop] = value
        return True

    def grab(self):
        time.sleep(self.period)
        self.n += 1
        self.grabbed[self.n % 256] = time.monotonic()
        return True

    def retrieve(self):
        time.sleep(0.02)  # decoding, after the capture time
        image = np.zeros((self.size[1], self.size[0], 3), np.uint8)
        image[0, 0, 0] = self.n % 256
        return True, image

    def read(self):  # the start's size check: no waiting
        self.n += 1
        return self.retrieve()

    def release(self):
        self.released = True


def test_opencv_camera_sets_the_calibrated_size_and_refuses_another():
    fake = FakeCapture((640, 480))
    with OpenCVCamera(0, K, DIST, (640, 480), capture=fake) as cam:
        assert fake.props == {cv2.CAP_PROP_FRAME_WIDTH: 640, cv2.CAP_PROP_FRAME_HEIGHT: 480,
                              cv2.CAP_PROP_BUFFERSIZE: 1}
        image, _ = cam.read()
        assert image.shape == (480, 640, 3)
    assert fake.released
    other = FakeCapture((1280, 720))
    with pytest.raises(CBLError) as e:
        OpenCVCamera(0, K, DIST, (640, 480), capture=other)
    assert "1280x720" in str(e.value) and "640x480" in str(e.value) and "\n" not in str(e.value)
    assert other.released


def test_opencv_camera_gives_the_newest_frame_once_stamped_at_its_grab():
    fake = FakeCapture(period=0.005)
    with OpenCVCamera(0, K, DIST, (640, 480), capture=fake) as cam:
        time.sleep(0.3)  # some 12 frames come meanwhile; the reader gets the last only
        image, stamp = cam.read()
        n = int(image[0, 0, 0])
        assert abs(n - fake.n % 256) <= 1 and n > 6
        assert stamp >= fake.grabbed[n]  # right after grab() returned ...
        assert stamp - fake.grabbed[n] < 0.015  # ... not after decoding (retrieve, 20 ms)
        image2, stamp2 = cam.read()
        assert int(image2[0, 0, 0]) != n and stamp2 > stamp  # never the same frame twice
    fake = FakeCapture(period=0.3)  # a slow camera: read() waits up to its timeout
    with OpenCVCamera(0, K, DIST, (640, 480), capture=fake) as cam:
        t = time.monotonic()
        image, stamp = cam.read(timeout=0.05)
        assert image is None and stamp >= t


def test_intrinsics_give_the_calibrated_size(tmp_path):
    save_intrinsics(tmp_path / "K.yaml", K, DIST, (640, 480))
    assert load_intrinsics(tmp_path / "K.yaml", with_size=True)[2] == (640, 480)
    text = "\n".join(l for l in (tmp_path / "K.yaml").read_text().splitlines() if "image_" not in l)
    (tmp_path / "K2.yaml").write_text(text + "\n")
    assert load_intrinsics(tmp_path / "K2.yaml")[0][0, 0] == 900.0
    with pytest.raises(CBLError, match="image size it was calibrated at"):
        load_intrinsics(tmp_path / "K2.yaml", with_size=True)


def test_stream_camera_with_nothing_there_is_a_one_line_error():
    port = free_port(HOST)
    with pytest.raises(CBLError, match="no camera server at") as e:
        StreamCamera(HOST, port)
    assert "\n" not in str(e.value)
    with socket.create_server((HOST, 0)) as srv:  # something else listens: it says no hello
        port = srv.getsockname()[1]

        def answer():
            c, _ = srv.accept()
            c.sendall(b"HTTP/1.0 200 OK\r\n\r\n")
            time.sleep(0.5)
            c.close()
        threading.Thread(target=answer, daemon=True).start()
        with pytest.raises(CBLError, match="not a cbl camera server"):
            StreamCamera(HOST, port, timeout=2.0)


class FakeSource:
    """Frames numbered in pixel (0, 0), 20 ms to take each."""

    def __init__(self):
        self.n = 0

    def camera_info(self):
        return {"width": 64, "height": 48, "K": K.tolist(), "dist": DIST.tolist(),
                "marker_spec": {"dictionary": "DICT_4X4_50", "base": {"id": 2, "length": 0.08}},
                "dictionary": "DICT_4X4_50", "task": "fake"}

    def capture(self):
        stamp = time.monotonic()
        time.sleep(0.02)
        self.n += 1
        image = np.zeros((48, 64, 3), np.uint8)
        image[0, 0, 0] = self.n % 256
        return image, stamp


def test_the_stream_serves_each_client_new_frames_only_and_survives_clients_that_leave():
    server = CameraServer(HOST, 0, FakeSource(), fps=25)
    try:
        a, b = StreamCamera(HOST, server.port), StreamCamera(HOST, server.port)
        assert a.size == (64, 48) and a.task == "fake" and a.marker_spec["base"]["id"] == 2
        np.testing.assert_allclose(a.K, K)
        # a client that asks for a frame and leaves before reading it, and one that says nonsense
        for junk in (FRAME_REQUEST, b"?"):
            raw = socket.create_connection((HOST, server.port))
            (n,) = HELLO_LENGTH.unpack(raw.recv(HELLO_LENGTH.size, socket.MSG_WAITALL))
            raw.recv(n, socket.MSG_WAITALL)
            raw.sendall(junk)
            raw.close()
        seen = {a: [], b: []}
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            for cam in (a, b):
                image, stamp = cam.read(timeout=0.5)
                assert image is not None
                seen[cam].append((int(image[0, 0, 0]), stamp))
        for frames in seen.values():
            numbers = [n for n, _ in frames]
            assert numbers == sorted(set(numbers))  # each frame once, in order
            assert len(numbers) >= 10
            assert all(time.monotonic() - s < 0.3 for _, s in frames[-1:])
        a.close()
        image, _ = b.read(timeout=0.5)
        assert image is not None  # the others' leaving did not stop it
        assert 15 < server.stats()["fps"] < 26  # at most the 25 asked
    finally:
        t = time.monotonic()
        server.close()
        assert time.monotonic() - t < 1.0
    image, _ = b.read(timeout=1.0)  # the server went: no more frames, no hang
    assert image is None
    assert b.error is not None
    b.close()


# ---------------------------------------------------------------------- the twin's pictures
@pytest.fixture(scope="module")
def plant():
    from cbl.ursim.twin_plant import TwinPlant

    p = TwinPlant("CBL-CubePushDifficult-v0", "table2", frequency=125)
    p.reset_scene(3)
    yield p
    p.close()


def _check_twin_frames(cam, frames=3, size=(1280, 720)):
    from bridge.aruco import detect_markers

    assert cam.size == size and cam.task == "CBL-CubePushDifficult-v0"
    stamps = []
    for _ in range(frames):
        image, stamp = cam.read(timeout=3.0)
        assert image is not None and image.shape == (size[1], size[0], 3)
        # a picture takes ~0.1 s here, more on a busy host; the first one may have waited
        assert 0.0 <= time.monotonic() - stamp < 0.4 + 0.2 * (not stamps)
        stamps.append(stamp)
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    base = cam.marker_spec["base"]
    found = {m.id for m in detect_markers(image, cam.K, cam.dist, base["length"])}
    assert base["id"] == 2 and 2 in found


@pytest.mark.slow
def test_the_twin_plant_streams_its_markers_while_it_steps(plant):
    """In this process: the picture is developed outside the plant's lock while the physics
    steps in another thread (as the controller's would)."""
    q0 = plant.joints()
    stop, errors = threading.Event(), []

    def stepper():
        i = 0
        try:
            while not stop.is_set():
                plant.step(q0 + np.array([0.1, 0, 0, 0, 0, 0]) * np.sin(i / 40))
                i += 1
                time.sleep(0.004)
        except Exception as e:  # noqa: BLE001
            errors.append(e)

    plant.camera()  # its first picture takes seconds
    t = threading.Thread(target=stepper)
    t.start()
    try:
        with CameraServer(HOST, 0, plant) as server, StreamCamera(HOST, server.port) as cam:
            _check_twin_frames(cam)
    finally:
        stop.set()
        t.join()
    assert not errors


@pytest.mark.slow
@pytest.mark.long  # ~15-20 s: make test-long (CI)
def test_the_twin_camera_process_streams_the_plants_scene(plant):
    from cbl.ursim.camera_server import CAMERA_SIZE, TwinCameraProcess

    with TwinCameraProcess(plant, HOST, 0) as proc, StreamCamera(HOST, proc.port) as cam:
        _check_twin_frames(cam, size=CAMERA_SIZE)  # the emulator's cheaper pictures
        plant.reset_scene(5)  # the picture follows the plant's scene: the cube moved
        marker_in_base = plant.world.truth()["object"] @ plant.world.mounts["object"][0]
        time.sleep(0.3)
        cam.read(timeout=3.0)
        image, _ = cam.read(timeout=3.0)
        from bridge.aruco import detect_markers

        spec = cam.marker_spec
        seen = {m.id: m for m in detect_markers(image, cam.K, cam.dist, lengths={
            spec[r]["id"]: spec[r]["length"] for r in ("base", "object")})}
        assert {2, 4} <= set(seen)
        T_cam_base = seen[2].T_cam_marker @ np.linalg.inv(np.asarray(spec["base"]["pose_in_base"]))
        seen_in_base = np.linalg.inv(T_cam_base) @ seen[4].T_cam_marker
        # one unfiltered 640x360 picture: 36 mm off measured (the filtered 1280x720 twin errs ~5 mm)
        assert np.linalg.norm(seen_in_base[:3, 3] - marker_in_base[:3, 3]) < 0.06
