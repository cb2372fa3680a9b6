"""The emulator's camera: the twin's pictures, with their capture times, over loopback TCP.

`CameraServer(host, port, source, fps)` serves the frames of `source`, anything with
`camera_info()` (the hello's contents: width, height, K, dist, marker_spec, dictionary,
task) and `capture()` -> (BGR uint8 image, stamp), the stamp being `time.monotonic()` when
the scene was taken (the system-wide monotonic clock, comparable across processes on this
host). A `TwinPlant` is such a source. A render thread captures at up to `fps` while a
client is connected and keeps only the newest frame; every client has its own thread.

The protocol is bridge.camera's (its docstring; the framing constants are defined there,
bridge/ imports nothing from cbl/): on connect a hello (uint32 length + JSON), then for
each one-byte request FRAME_REQUEST the newest frame this client has not had, waiting for
the next picture if it had the newest: FRAME_HEADER (float64 stamp, uint32 width, height,
channels) + the raw BGR bytes. A frame is never sent twice to one client.

Rendering in the process whose real-time thread steps the physics does not work: SAPIEN
holds the GIL while it renders (about 50-100 ms a picture at 1280x720 on lavapipe), which
stalls the servo loop for as long. `TwinCameraProcess(plant, host, port, fps)` therefore
runs the server in a child process, on a second copy of the twin's scene that is set to
the plant's state (bodies and joints, `TwinPlant.snapshot()`, about 0.1 ms under the
plant's lock) before each picture; the picture is stamped with the time of that snapshot.
"""
from __future__ import annotations

import multiprocessing
import os
import socket
import sys
import threading
import time

import numpy as np

from bridge.camera import DEFAULT_PORT, FRAME_REQUEST, encode_frame_header, encode_hello
from bridge.twin_camera import FOCAL_PX, IMAGE_SIZE
from cbl_core.errors import CBLError

POLL_S = 0.1  # s: how often blocked threads look at the stop flag
# The emulator's pictures: half the lock-step twin's 1280x720, the same field of view. The
# CPU renderer (lavapipe) and the bridge's ArUco detection share this host's two cores with
# both servo loops; at full size a picture took 90 to 140 ms to make, and arrived too old.
CAMERA_SIZE = (640, 360)
SEND_TIMEOUT_S = 5.0  # a client that takes no bytes for this long is dropped


class CameraServer:
    """See the module docstring. `port` 0: any free port (then `.port`)."""

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, source=None, fps: float = 30.0):
        if source is None:
            raise CBLError("the camera server needs a source of pictures")
        if not (fps > 0):
            raise CBLError(f"camera fps must be > 0, got {fps!r}")
        self.source, self.fps = source, float(fps)
        self._info = dict(source.camera_info(), fps=self.fps)
        self._hello = encode_hello(self._info)
        try:
            self._listener = socket.create_server((host, int(port)), reuse_port=False)
        except OSError as e:
            raise CBLError(f"the camera server cannot listen on {host}:{port}: {e.strerror or e}") from None
        self._listener.settimeout(POLL_S)
        self.host, self.port = host, self._listener.getsockname()[1]
        self._stop = threading.Event()
        self._cond = threading.Condition()
        self._frame, self._seq = None, 0  # the newest (header, image bytes) and its number
        self._clients: dict = {}  # socket -> thread
        self._clients_lock = threading.Lock()
        self.error = None  # why the render thread stopped, if it did
        self.frames, self._render_s = 0, 0.0
        self._threads = [threading.Thread(target=self._accept, name="camera-accept", daemon=True),
                         threading.Thread(target=self._render, name="camera-render", daemon=True)]
        for t in self._threads:
            t.start()

    # ------------------------------------------------------------------ status
    def stats(self) -> dict:
        """Frames captured, the rate achieved while rendering, clients now, why it stopped."""
        with self._clients_lock:
            clients = len(self._clients)
        n = self.frames
        return {"frames": n, "fps": n / self._render_s if self._render_s > 0 else 0.0,
                "clients": clients, "error": self.error}

    # ------------------------------------------------------------------ threads
    def _render(self) -> None:
        period = 1.0 / self.fps
        while not self._stop.is_set():
            with self._clients_lock:
                idle = not self._clients
            if idle:  # nobody watches: leave the CPU to the servo loop
                self._stop.wait(POLL_S)
                continue
            t0 = time.monotonic()
            try:
                image, stamp = self.source.capture()
            except Exception as e:  # noqa: BLE001 (the clients then wait in vain; stats() says why)
                if not self._stop.is_set():
                    self.error = f"{e.__class__.__name__}: {e}"
                    print(f"cbl ursim camera: stopped rendering: {self.error}", file=sys.stderr)
                break
            image = np.ascontiguousarray(image, np.uint8)
            frame = (encode_frame_header(image, stamp), memoryview(image).cast("B"))
            with self._cond:
                self._frame, self._seq = frame, self._seq + 1
                self._cond.notify_all()
            self.frames += 1
            spent = time.monotonic() - t0
            self._stop.wait(max(0.0, period - spent))
            self._render_s += time.monotonic() - t0
        with self._cond:
            self._cond.notify_all()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                sock, _ = self._listener.accept()
            except socket.timeout:
                continue
            except OSError:
                break
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            t = threading.Thread(target=self._serve, args=(sock,), name="camera-client", daemon=True)
            with self._clients_lock:
                if self._stop.is_set():
                    sock.close()
                    break
                self._clients[sock] = t
            t.start()

    def _serve(self, sock: socket.socket) -> None:
        sent = 0  # the number of the last frame this client had
        try:
            sock.settimeout(SEND_TIMEOUT_S)
            sock.sendall(self._hello)
            sock.settimeout(POLL_S)
            while not self._stop.is_set():
                try:
                    req = sock.recv(1)
                except socket.timeout:
                    continue
                if req != FRAME_REQUEST:  # b"": the client left; anything else: not our client
                    break
                with self._cond:
                    while self._seq <= sent and not self._stop.is_set() and self.error is None:
                        self._cond.wait(POLL_S)
                    if self._seq <= sent:
                        break
                    (header, data), sent = self._frame, self._seq
                sock.settimeout(SEND_TIMEOUT_S)
                sock.sendall(header)
                sock.sendall(data)
                sock.settimeout(POLL_S)
        except OSError:
            pass  # the client went away (reset, broken pipe) or is stuck: drop it
        finally:
            with self._clients_lock:
                self._clients.pop(sock, None)
            sock.close()

    # ------------------------------------------------------------------ closing
    def close(self) -> None:
        """Stop serving: within about POLL_S plus one capture."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        self._listener.close()
        with self._clients_lock:
            clients = list(self._clients.items())
        for sock, _ in clients:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        deadline = time.monotonic() + 1.0
        for t in self._threads + [t for _, t in clients]:
            if t is not threading.current_thread():
                t.join(timeout=max(0.05, deadline - time.monotonic()))

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ---------------------------------------------------------------------- in a child process
class _MirroredTwin:
    """The child's source: its own twin scene, set to the plant's state before each picture."""

    def __init__(self, conn, task, discrepancy: dict, seed: int):
        from bridge.twin import TwinDiscrepancy, TwinWorld

        self._conn = conn
        self.world = TwinWorld(task, TwinDiscrepancy(**discrepancy), seed=seed)
        w, h = CAMERA_SIZE
        self.camera = self.world.camera(fast_noise=True, size=CAMERA_SIZE, focal=FOCAL_PX * w / IMAGE_SIZE[0])
        # The first picture of a camera takes seconds (lavapipe builds its pipelines): take
        # it before the server opens, so its first client waits one picture only.
        self.camera.update()
        self.camera.develop()

    def camera_info(self) -> dict:
        from cbl.ursim.twin_plant import camera_info

        return camera_info(self.world, self.camera)

    def capture(self):
        self._conn.send("snapshot")
        reply = self._conn.recv()
        if isinstance(reply, BaseException):
            raise CBLError(f"the plant gives no state: {reply}")
        state, stamp = reply
        self.world.u.set_state_dict(state)
        self.camera.update()
        return self.camera.develop(), stamp


def _child_main(conn, ctrl, task, discrepancy, seed, host, port, fps, nice, render_threads):
    try:
        if nice:
            os.nice(nice)  # the servo loop in the parent comes first
        if render_threads:  # before the Vulkan driver loads: lavapipe's rasteriser threads
            os.environ["LP_NUM_THREADS"] = str(int(render_threads))
        source = _MirroredTwin(conn, task, discrepancy, seed)
        server = CameraServer(host, port, source, fps)
    except Exception as e:  # noqa: BLE001
        ctrl.send(("error", str(e) or e.__class__.__name__))
        return
    ctrl.send(("ready", server.port))
    try:
        while True:
            try:
                msg = ctrl.recv()
            except EOFError:
                break
            if msg == "stats":
                ctrl.send(server.stats())
            elif msg == "stop":
                break
    finally:
        server.close()
        # no teardown of SAPIEN and torch: seconds, for a process whose scene is a copy
        os._exit(0)


class TwinCameraProcess:
    """A CameraServer in a child process, rendering the state of `plant` (a TwinPlant, see
    the module docstring). `nice`: the child's niceness increment (default 5: the bridge's
    own threads come first, while at +10 the camera starved for seconds when the bridge
    refined); `render_threads`: lavapipe's thread count in the child (LP_NUM_THREADS;
    default 1, one runnable thread fewer on a small host; None: one per core)."""

    START_TIMEOUT_S = 120.0

    def __init__(self, plant, host: str = "127.0.0.1", port: int = DEFAULT_PORT, fps: float = 30.0,
                 nice: int = 5, render_threads: int | None = 1):
        ctx = multiprocessing.get_context("spawn")
        self._plant = plant
        self._conn, child_conn = ctx.Pipe()
        self._ctrl, child_ctrl = ctx.Pipe()
        self._ctrl_lock = threading.Lock()
        w = plant.world
        self._proc = ctx.Process(target=_child_main, name="cbl-ursim-camera", daemon=True,
                                 args=(child_conn, child_ctrl, w.task, w.discrepancy.to_dict(), w.seed,
                                       host, int(port), float(fps), int(nice), render_threads))
        self._proc.start()
        child_conn.close()
        child_ctrl.close()
        self._feed = threading.Thread(target=self._serve_snapshots, name="camera-feed", daemon=True)
        self._feed.start()
        if not self._ctrl.poll(self.START_TIMEOUT_S):
            self.close()
            raise CBLError(f"the camera process did not start within {self.START_TIMEOUT_S:g} s")
        try:
            kind, value = self._ctrl.recv()
        except EOFError:
            kind, value = "error", f"exit code {self._proc.exitcode}"
        if kind != "ready":
            self.close()
            raise CBLError(f"the camera process failed: {value}")
        self.host, self.port = host, value

    def _serve_snapshots(self) -> None:
        from cbl_core.realtime import make_realtime

        make_realtime("ursim's camera feed")  # it takes the GIL and the plant's lock (see ursim.dashboard)
        while True:
            try:
                self._conn.recv()
                self._conn.send(self._plant.snapshot())
            except (EOFError, OSError):
                return
            except Exception as e:  # noqa: BLE001 (the plant is closed: the child stops rendering)
                try:
                    self._conn.send(e)
                except OSError:
                    pass
                return

    def stats(self) -> dict:
        with self._ctrl_lock:
            self._ctrl.send("stats")
            return self._ctrl.recv() if self._ctrl.poll(2.0) else {}

    def close(self) -> None:
        with self._ctrl_lock:
            try:
                self._ctrl.send("stop")
            except OSError:
                pass
        self._proc.join(timeout=3.0)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(timeout=1.0)
        self._feed.join(timeout=1.0)  # it sees the child's end close
        self._conn.close()
        self._ctrl.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
