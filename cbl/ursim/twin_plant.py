"""The twin as the emulator's plant: the task's ManiSkill scene, stepped in wall-clock time.

`TwinPlant(task, discrepancy, seed, frequency)` runs the bridge's twin (bridge.twin.
TwinWorld, with the Table II discrepancies or none) at the controller's servo rate: one
`step` is one servo period (125 Hz for a UR5 on a CB3, 500 Hz for a UR5e), the joint
drives (ManiSkill's pd_joint_pos) aimed at the controller's target, with the physics at
500 Hz (4 sub-steps a period at 125 Hz, 1 at 500 Hz). The drives lag the target as the
real joints do, and a link of the arm touching an obstacle of the task is `arm_contact()`,
the controller's protective stop.

Of the Table II discrepancies the twin's scene carries the base offset, the object's offset,
friction and mass, and the camera's pixel noise. `latency_steps` is not the plant's: it is
TwinRobot's command queue (bridge.twin), and behind the emulator the command path has its
own lag (RTDE, the controller's servo lookahead), so the plant ignores it.

Threads: the controller steps the plant from its real-time thread; pictures are taken in
another (cbl.ursim.camera_server). One lock guards the scene: `step`, `reset_scene`,
`snapshot` and the first half of `capture` (the bodies' poses into the renderer, ~0.1 ms)
hold it; the picture itself (`TwinCamera.develop`, tens of ms) is taken outside it, so a
step waits for at most a pose update. But rendering in this process still stalls the
stepping thread for the picture's whole duration, because SAPIEN holds the GIL while it
renders: for real time use camera_server.TwinCameraProcess, which renders a copy of the
scene in a child process from `snapshot()`.
"""
from __future__ import annotations

import threading
import time

import numpy as np

from cbl_core.errors import CBLError

from .plant import Plant

MIN_FREQUENCY, MAX_FREQUENCY = 10, 1000  # Hz


def camera_info(world, camera) -> dict:
    """The hello of the camera stream (bridge.camera) for a TwinWorld and its camera."""
    w, h = camera.size
    return {"width": int(w), "height": int(h), "K": np.asarray(camera.K, float).tolist(),
            "dist": np.asarray(camera.dist, float).reshape(-1).tolist(), "marker_spec": world.marker_spec(),
            "dictionary": world.dictionary, "task": world.task}


def _numpy_state(state):
    """ManiSkill's state dict (torch tensors) as numpy arrays, to pickle or keep."""
    if isinstance(state, dict):
        return {k: _numpy_state(v) for k, v in state.items()}
    return state.cpu().numpy().copy()


class TwinPlant(Plant):
    """See the module docstring. `discrepancy`: "table2" (bridge.twin.TABLE_II), "none", or a
    TwinDiscrepancy; `seed`: the twin's (camera noise); the scene starts at the IC of
    `ic_seed` until `reset_scene` puts another."""

    def __init__(self, task: str, discrepancy="table2", seed: int = 0, frequency: float = 125.0,
                 ic_seed: int = 0):
        from bridge.twin import TABLE_II, TwinDiscrepancy, TwinWorld

        if isinstance(discrepancy, str):
            if discrepancy not in ("table2", "none"):
                raise CBLError(f"twin discrepancy must be table2 or none, got {discrepancy!r}")
            discrepancy = TABLE_II if discrepancy == "table2" else TwinDiscrepancy()
        f = float(frequency)
        if not (np.isfinite(f) and f == int(f) and MIN_FREQUENCY <= f <= MAX_FREQUENCY):
            raise CBLError(f"twin plant frequency must be a whole number of Hz in "
                           f"[{MIN_FREQUENCY}, {MAX_FREQUENCY}], got {frequency!r}")
        self.frequency = int(f)
        self.period = 1.0 / self.frequency
        self._lock = threading.Lock()          # the scene: physics, state, pose updates
        self._picture_lock = threading.Lock()  # the renderer (taken before _lock, never after)
        self._closed = False
        self.world = TwinWorld(task, discrepancy, seed=seed, control_freq=self.frequency)
        self.task = task
        self._camera = None
        self.reset_scene(ic_seed)

    # ------------------------------------------------------------------ the Plant
    def _read_joints(self) -> None:
        robot = self.world.u.agent.robot
        self._q = robot.get_qpos()[0].cpu().numpy().astype(float)
        self._qd = robot.get_qvel()[0].cpu().numpy().astype(float)

    def joints(self) -> np.ndarray:
        return self._q.copy()

    def joint_speeds(self) -> np.ndarray:
        return self._qd.copy()

    def step(self, q_target: np.ndarray) -> None:
        if abs(self.period * self.frequency - 1.0) > 1e-6:
            raise CBLError(f"the twin plant runs at {self.frequency} Hz but is stepped every "
                           f"{self.period * 1e3:g} ms: make it with frequency={1.0 / self.period:g}")
        q = np.asarray(q_target, float).reshape(-1)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise CBLError(f"joint target must be 6 finite numbers, got {q_target!r}")
        with self._lock:
            self._check_open()
            self._contact = self.world.step_servo(q)
            self._steps += 1
            self._read_joints()

    def arm_contact(self) -> bool:
        """A link of the arm (not its base) touching an obstacle of the task (table, wall,
        cabinet) in the last step, with the task's impulse threshold (actors/tasks/common.py)."""
        return self._contact

    def reset_scene(self, ic_seed: int) -> dict:
        from actors.envs import check_seed

        ic_seed = check_seed(ic_seed)
        with self._lock:
            self._check_open()
            ic = self.world.reset(ic_seed)
            self._ic_seed, self._steps, self._contact = ic_seed, 0, False
            self._read_joints()
        return ic

    def scene_status(self) -> dict:
        """success and collision (latched for the episode, as the task counts them) of the
        scene since its reset, the IC seed, and the simulated time since the reset (s)."""
        with self._lock:  # the task's evaluation reads the physics the loop steps
            w = self.world
            return {"success": w.success, "collision": w.collision, "ic_seed": self._ic_seed,
                    "time": self._steps * self.period}

    def close(self) -> None:
        with self._picture_lock, self._lock:
            if not self._closed:
                self._closed = True
                self.world.close()

    def _check_open(self) -> None:
        if self._closed:
            raise CBLError("the twin plant is closed")

    # ------------------------------------------------------------------ the camera
    def camera(self):
        """The twin's TwinCamera, stamping in time.monotonic(). Made on the first call, which
        also takes a first picture: that one costs seconds (lavapipe builds its pipelines)."""
        with self._picture_lock:
            with self._lock:
                self._check_open()
                if self._camera is not None:
                    return self._camera
                camera = self.world.camera(clock=time.monotonic, fast_noise=True)
                camera.update()
            camera.develop()
            self._camera = camera
            return camera

    def camera_info(self) -> dict:
        return camera_info(self.world, self.camera())

    def capture(self):
        """(BGR image, stamp): the scene as it was at `stamp` (time.monotonic()). The scene's
        lock is held only while the poses go into the renderer, not over the picture."""
        camera = self._camera or self.camera()
        with self._picture_lock:
            with self._lock:
                self._check_open()
                camera.update()
                stamp = time.monotonic()
            return camera.develop(), stamp

    def snapshot(self):
        """(state, stamp): the scene's state (ManiSkill's state dict as numpy arrays: every
        body's pose and every joint) and the time.monotonic() it was taken at, for a copy of
        the scene to render (camera_server.TwinCameraProcess)."""
        with self._lock:
            self._check_open()
            state = self.world.u.get_state_dict()
            stamp = time.monotonic()
        return _numpy_state(state), stamp
