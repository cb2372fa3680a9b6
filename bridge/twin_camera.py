"""The twin's camera, which renders ArUco markers on the twin's bodies through a SAPIEN
camera. Like the real cameras (bridge.camera: OpenCVCamera, StreamCamera) it gives
(BGR image, stamp) from `read()` and its intrinsics as `K` and `dist`, so perception
cannot tell them apart.

The twin's markers are textured quads (the marker image of the run's dictionary inside a
white quiet zone) that follow the body they are mounted on: before every picture each
quad is put at body pose x mounting pose. They are visual only and touch no physics.
`marker_noise` adds Gaussian noise (grey levels, per pixel) to every picture: the whole
perception path runs on real, imperfect pixels.
"""
from __future__ import annotations

import cv2
import numpy as np
import sapien

from .aruco import get_dictionary

IMAGE_SIZE = (1280, 720)
FOCAL_PX = 900.0  # about 70 degrees across, a common webcam's field of view
PIXELS_PER_CELL = 16  # texture resolution of the marker image


def _look_at(eye, target, up=(0.0, 0.0, 1.0)) -> sapien.Pose:
    """The SAPIEN camera entity pose (x forward, y left, z up) at `eye` looking at `target`."""
    eye, target, up = (np.asarray(v, float) for v in (eye, target, up))
    forward = target - eye
    forward /= np.linalg.norm(forward)
    left = np.cross(up, forward)
    left /= np.linalg.norm(left)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([forward, left, np.cross(forward, left)])
    T[:3, 3] = eye
    return sapien.Pose(T)


def marker_quad(dictionary: str, marker_id: int, length: float, quiet_cells: float = 1.0):
    """A SAPIEN render shape: the marker's image, `length` m across its black square, with
    `quiet_cells` cells of white around it, in the quad's xy plane facing +z; image up is +y
    (the marker frame of bridge.aruco)."""
    d = get_dictionary(dictionary)
    cells = d.markerSize + 2
    side = cells * PIXELS_PER_CELL
    pad = int(round(quiet_cells * PIXELS_PER_CELL))
    img = cv2.aruco.generateImageMarker(d, int(marker_id), side)
    img = cv2.copyMakeBorder(img, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)
    rgba = np.dstack([img, img, img, np.full_like(img, 255)]).astype(np.uint8)
    material = sapien.render.RenderMaterial(base_color=[1.0, 1.0, 1.0, 1.0], roughness=0.9)
    material.base_color_texture = sapien.render.RenderTexture2D(rgba, "R8G8B8A8Unorm")
    h = 0.5 * length * img.shape[0] / side
    vertices = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], np.float32)
    uvs = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    normals = np.tile(np.float32([0, 0, 1]), (4, 1))
    triangles = np.array([[0, 2, 1], [0, 3, 2]], np.uint32)
    return sapien.render.RenderShapeTriangleMesh(vertices, triangles, normals, uvs, material)


class TwinCamera:
    """A fixed camera in the twin's scene at `eye` looking at `target` (each task's place is
    in bridge.scenes). `mounts`: {marker id: (pose_of() -> 4x4 of the body in the scene,
    4x4 of the marker on that body, length, quiet cells)}."""

    def __init__(self, scene: sapien.Scene, mounts: dict, eye, target, dictionary: str = "DICT_4X4_50",
                 size=IMAGE_SIZE, focal=FOCAL_PX,
                 marker_noise: float = 0.0, clock=None, seed: int = 0, fast_noise: bool = False):
        self.scene, self.size, self.marker_noise, self.clock = scene, tuple(size), float(marker_noise), clock
        # fast_noise: the same noise from OpenCV's generator, about 14 ms a 1280x720 picture
        # instead of 100 (for the UR emulator's camera, which runs in wall-clock time); other values
        # of the seeded noise than the default's, so lock-step twin runs keep the default.
        self.fast_noise = bool(fast_noise)
        self._noise = None
        self._rng = np.random.default_rng(seed)
        w, h = self.size
        self.K = np.array([[focal, 0.0, w / 2.0], [0.0, focal, h / 2.0], [0.0, 0.0, 1.0]])
        self.dist = np.zeros(5)
        self._camera = sapien.render.RenderCameraComponent(w, h)
        self._camera.set_perspective_parameters(0.01, 10.0, focal, focal, w / 2.0, h / 2.0, 0.0)
        self._camera_entity = sapien.Entity()
        self._camera_entity.add_component(self._camera)
        self._camera_entity.set_pose(_look_at(eye, target))
        scene.add_entity(self._camera_entity)
        self._quads = {}
        for marker_id, (pose_of, local, length, quiet) in mounts.items():
            body = sapien.render.RenderBodyComponent()
            body.attach(marker_quad(dictionary, marker_id, length, quiet))
            entity = sapien.Entity()
            entity.add_component(body)
            scene.add_entity(entity)
            self._quads[int(marker_id)] = (entity, pose_of, np.asarray(local, float))

    def T_world_marker(self, marker_id: int) -> np.ndarray:
        _, pose_of, local = self._quads[int(marker_id)]
        return np.asarray(pose_of(), float) @ local

    def T_cam_world(self) -> np.ndarray:
        """World to the OpenCV camera frame (x right, y down, z forward)."""
        return np.vstack([self._camera.get_extrinsic_matrix(), [0.0, 0.0, 0.0, 1.0]]).astype(float)

    def truth(self, marker_id: int) -> np.ndarray:
        """The marker's true pose in the camera frame (4x4), as perception should find it."""
        return self.T_cam_world() @ self.T_world_marker(marker_id)

    def update(self) -> None:
        """Put the scene as it is now into the picture to come: the marker quads onto their
        bodies and the bodies' poses into the renderer. This reads the physics; `develop`
        does not, so a caller that steps the physics in another thread holds its lock over
        this call only (cbl.ursim.twin_plant)."""
        for marker_id, (entity, _, _) in self._quads.items():
            entity.set_pose(sapien.Pose(self.T_world_marker(marker_id)))
        self.scene.update_render()

    def develop(self) -> np.ndarray:
        """The BGR uint8 picture of the scene as of the last `update`."""
        self._camera.take_picture()
        rgba = self._camera.get_picture("Color")
        rgb = rgba[..., :3] if rgba.dtype == np.uint8 else (np.clip(rgba[..., :3], 0, 1) * 255).astype(np.uint8)
        image = np.ascontiguousarray(rgb[..., ::-1])
        if self.marker_noise > 0 and self.fast_noise:
            # OpenCV's generator into int16, added with saturation: 14 ms a 1280x720 picture
            # against numpy's 37 (float32) or 100 (float64).
            if self._noise is None or self._noise.shape != image.shape:
                self._noise = np.empty(image.shape, np.int16)
                cv2.setRNGSeed(int(self._rng.integers(2 ** 31)))
            sigma = (self.marker_noise,) * image.shape[2]
            cv2.randn(self._noise, (0.0,) * image.shape[2], sigma)
            image = cv2.convertScaleAbs(cv2.max(cv2.add(image, self._noise, dtype=cv2.CV_16S), 0))
        elif self.marker_noise > 0:
            noise = self._rng.normal(0.0, self.marker_noise, image.shape)
            image = np.clip(image.astype(float) + noise, 0, 255).astype(np.uint8)
        return image

    def read(self):
        """(BGR uint8 image, stamp): the picture of the scene as it is now."""
        self.update()
        image = self.develop()
        return image, (self.clock() if self.clock is not None else 0.0)


# The real camera lives in bridge.camera now; imported here for the callers of old.
from .camera import OpenCVCamera  # noqa: E402,F401
