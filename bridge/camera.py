"""The bridge's cameras outside the twin: a real one through OpenCV (`OpenCVCamera`) and the
picture stream of the UR emulator's twin (`StreamCamera`, the client of
cbl.ursim.camera_server). Like the twin's own camera (bridge.twin_camera.TwinCamera) they
give (BGR image, stamp) from `read()` and their intrinsics as `K` and `dist`.

Both run a grab thread that keeps only the newest frame, so a reader never gets a picture
that waited in a queue. `read()` returns the newest frame it has not returned before,
waiting up to a timeout for one, else (None, now). The stamp is the capture time on the
host's monotonic clock (`time.monotonic()`, comparable across processes on one host): for
a real camera the moment `grab()` returned, for the stream the time the server took its
picture of the scene.

The camera stream's protocol (TCP, default port DEFAULT_PORT = 30100; the framing
constants below are the one definition, which the server imports):
- on connect the server sends a hello: HELLO_LENGTH (uint32, big-endian, the byte count)
  and that many bytes of UTF-8 JSON: {"protocol": PROTOCOL, "width", "height", "K" (3x3),
  "dist" (list), "marker_spec" (the M.yaml contents, as bridge.twin.TwinWorld.marker_spec
  gives them), "dictionary", "task", "fps"};
- then, each time the client sends FRAME_REQUEST (one byte), the server answers with the
  newest frame it has not yet sent to this client, waiting for the next picture if it has
  sent the newest already: FRAME_HEADER (float64 capture stamp, uint32 width, height,
  channels; big-endian) and width x height x channels bytes of the BGR image, row-major;
- either side may close at any time; any other request byte closes the connection.
"""
from __future__ import annotations

import json
import socket
import struct
import threading
import time

import numpy as np

from cbl_core.errors import CBLError

DEFAULT_PORT = 30100
PROTOCOL = 1
HELLO_LENGTH = struct.Struct("!I")
FRAME_HEADER = struct.Struct("!dIII")  # capture stamp (s, time.monotonic), width, height, channels
FRAME_REQUEST = b"F"
MAX_HELLO_BYTES = 1 << 20
MAX_FRAME_BYTES = 64 << 20
HELLO_KEYS = ("width", "height", "K", "dist", "marker_spec", "dictionary", "task")
READ_TIMEOUT = 1.0  # s: how long read() waits for a frame it has not returned yet


def encode_hello(info: dict) -> bytes:
    body = json.dumps({"protocol": PROTOCOL, **info}).encode()
    return HELLO_LENGTH.pack(len(body)) + body


def encode_frame_header(image: np.ndarray, stamp: float) -> bytes:
    h, w = image.shape[:2]
    c = 1 if image.ndim == 2 else image.shape[2]
    return FRAME_HEADER.pack(float(stamp), w, h, c)


class _Newest:
    """The newest frame only, and whether the reader has had it."""

    def __init__(self):
        self._cond = threading.Condition()
        self._frame = None  # (image, stamp)
        self._fresh = False
        self._closed = False

    def put(self, image, stamp) -> None:
        with self._cond:
            self._frame, self._fresh = (image, float(stamp)), True
            self._cond.notify_all()

    def end(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def take(self, timeout: float):
        with self._cond:
            self._cond.wait_for(lambda: self._fresh or self._closed, timeout=max(0.0, timeout))
            if not self._fresh:
                return None, time.monotonic()
            self._fresh = False
            return self._frame


class _Grabber:
    """A daemon thread calling `self._grab_once()` until closed; frames go to `_newest`."""

    name = "camera"

    def _start_grabbing(self) -> None:
        self._newest = _Newest()
        self._stop = threading.Event()
        self.error = None  # why grabbing ended, if it did
        self.frames = 0
        self._thread = threading.Thread(target=self._run, name=f"{self.name}-grab", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                frame = self._grab_once()
                if frame is not None:
                    self.frames += 1
                    self._newest.put(*frame)
        except Exception as e:  # noqa: BLE001 (the reader sees it as no frames and `error`)
            if not self._stop.is_set():
                self.error = f"{e.__class__.__name__}: {e}" if str(e) else e.__class__.__name__
        finally:
            self._newest.end()
            self._release()

    def read(self, timeout: float | None = None):
        """(BGR image, capture stamp) of the newest frame not returned before, waiting up to
        `timeout` s (READ_TIMEOUT) for one; (None, time.monotonic()) when none came."""
        return self._newest.take(READ_TIMEOUT if timeout is None else timeout)

    def close(self) -> None:
        self._stop.set()
        self._interrupt()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _interrupt(self) -> None:
        pass

    def _release(self) -> None:
        pass


class OpenCVCamera(_Grabber):
    """A real camera through OpenCV's VideoCapture. `size` (w, h) is the image size its
    intrinsics K, dist were calibrated at (K.yaml's image_width, image_height): the camera
    is set to it, and a camera that delivers another size is refused. `capture` replaces
    `cv2.VideoCapture(index)` (tests inject a fake one)."""

    name = "opencv-camera"
    CHECK_FRAMES = 3  # frames read at start to check the size
    RETRY_S = 0.01    # pause after a failed grab

    def __init__(self, index: int, K, dist, size, capture=None):
        import cv2

        self.K, self.dist = np.asarray(K, float).reshape(3, 3), np.asarray(dist, float).reshape(1, -1)
        try:
            w, h = (int(s) for s in size)
        except (TypeError, ValueError):
            raise CBLError(f"camera image size must be (width, height), got {size!r}") from None
        self.size, self.index = (w, h), index
        cap = capture if capture is not None else cv2.VideoCapture(int(index))
        if not cap.isOpened():
            raise CBLError(f"camera {index} cannot be opened")
        try:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, w)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, h)
            cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
            for _ in range(self.CHECK_FRAMES):
                ok, image = cap.read()
                if not ok or image is None:
                    raise CBLError(f"camera {index} opened but gives no frames")
                got = (image.shape[1], image.shape[0])
                if got != self.size:
                    raise CBLError(f"camera {index} gives {got[0]}x{got[1]} frames but its intrinsics "
                                   f"were calibrated at {w}x{h}")
        except BaseException:
            cap.release()
            raise
        self._cap = cap
        self._start_grabbing()

    def _grab_once(self):
        if not self._cap.grab():
            time.sleep(self.RETRY_S)
            return None
        stamp = time.monotonic()  # the frame's capture time: grab() returns once it is taken
        ok, image = self._cap.retrieve()
        if not ok or image is None or (image.shape[1], image.shape[0]) != self.size:
            return None
        return image, stamp

    def _release(self) -> None:
        self._cap.release()


def _recv_exact(sock: socket.socket, n: int, stop: threading.Event) -> bytearray:
    buf = bytearray(n)
    view, got = memoryview(buf), 0
    while got < n:
        if stop.is_set():
            raise ConnectionAbortedError("closed")
        try:
            k = sock.recv_into(view[got:], n - got)
        except socket.timeout:
            continue
        if k == 0:
            raise ConnectionResetError("the camera server closed the connection")
        got += k
    return buf


class StreamCamera(_Grabber):
    """The camera stream of `cbl ursim` (cbl.ursim.camera_server): `K`, `dist`, `size`,
    `marker_spec`, `dictionary` and `task` come from the server's hello."""

    name = "stream-camera"
    POLL_S = 0.25  # socket timeout, so close() is seen while waiting for a frame

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, timeout: float = 5.0):
        where = f"{host}:{port}"
        try:
            sock = socket.create_connection((host, int(port)), timeout=timeout)
        except ConnectionRefusedError:
            raise CBLError(f"no camera server at {where} (connection refused): is `cbl ursim` "
                           f"running with its camera on that port?") from None
        except (socket.timeout, TimeoutError):
            raise CBLError(f"no answer from a camera server at {where} within {timeout:g} s") from None
        except OSError as e:
            raise CBLError(f"cannot reach a camera server at {where}: {e.strerror or e}") from None
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            stop = threading.Event()
            (n,) = HELLO_LENGTH.unpack(_recv_exact(sock, HELLO_LENGTH.size, stop))
            if n > MAX_HELLO_BYTES:
                raise ValueError(f"hello of {n} bytes")
            hello = json.loads(bytes(_recv_exact(sock, n, stop)).decode())
            missing = [k for k in HELLO_KEYS if k not in hello]
            if missing or hello.get("protocol") != PROTOCOL:
                raise ValueError(f"protocol {hello.get('protocol')!r}, missing {missing}")
            self.K = np.asarray(hello["K"], float).reshape(3, 3)
            self.dist = np.asarray(hello["dist"], float).reshape(1, -1)
        except socket.timeout:
            sock.close()
            raise CBLError(f"the server at {where} sent no camera hello within {timeout:g} s") from None
        except (OSError, ValueError, TypeError) as e:  # JSON errors are ValueErrors
            sock.close()
            raise CBLError(f"the server at {where} is not a cbl camera server ({e})") from None
        self.hello, self.where = hello, where
        self.size = (int(hello["width"]), int(hello["height"]))
        self.marker_spec, self.dictionary, self.task = hello["marker_spec"], hello["dictionary"], hello["task"]
        sock.settimeout(self.POLL_S)
        self._sock = sock
        self._start_grabbing()

    def _grab_once(self):
        self._sock.sendall(FRAME_REQUEST)
        stamp, w, h, c = FRAME_HEADER.unpack(_recv_exact(self._sock, FRAME_HEADER.size, self._stop))
        if w * h * c > MAX_FRAME_BYTES:
            raise ValueError(f"frame of {w}x{h}x{c} from {self.where}")
        data = _recv_exact(self._sock, w * h * c, self._stop)
        return np.frombuffer(data, np.uint8).reshape((h, w, c) if c > 1 else (h, w)), stamp

    def _interrupt(self) -> None:
        try:
            self._sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass

    def _release(self) -> None:
        self._sock.close()
