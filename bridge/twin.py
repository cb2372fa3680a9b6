"""The twin: a second, separate SAPIEN instance standing in for the real robot and scene.

`TwinWorld` is the task's own ManiSkill scene, run apart from the bridge's mirror, with
configurable discrepancies from what the mirror assumes (`TwinDiscrepancy`): the robot's
base off its nominal place, the object (the cube; the drawer's cabinet) off where the IC
put it, noisy camera pixels, a different friction and mass of the object (the cube; the
drawer), and command latency. Its camera (bridge.twin_camera) renders the ArUco markers
mounted on its bodies (bridge.scenes), so the bridge perceives the twin as it would the
real scene, through pixels.

`TwinRobot` is the robot backend (bridge.robot.RobotBackend) on the twin: the bridge's
safety monitor drives it exactly as it drives the UR5. It runs in lock step: every
`servo_to` is one control period of the twin (the nearest IK solution of the pose becomes
the joint target, `latency_steps` periods later) and advances the twin's clock, which the
bridge's watchdog and marker ages use, so a run is reproducible and as fast as the physics.
A contact of the arm with an obstacle is the twin's protective stop, as on the UR5.
"""
from __future__ import annotations

import collections
import dataclasses

import numpy as np
import sapien

from cbl_core import ur5_kinematics as kin
from cbl_core.errors import CBLError

from .perception import MARKER_IDS
from .robot import RobotBackend, as_pose
from .scenes import scene_for
RESET_SECONDS = 30.0  # s of twin time to put the scene back between episodes, as a person would
MIN_SIM_FREQ = 500  # Hz: the physics rate of a twin run at its own control rate (UR servo rates divide it)


def sim_freq_for(control_freq) -> int:
    """The physics rate (Hz) of a twin stepped `control_freq` times a second: the smallest
    multiple of it of at least MIN_SIM_FREQ (ManiSkill needs sim_freq % control_freq == 0)."""
    f = float(control_freq)
    if not (np.isfinite(f) and f > 0 and f == int(f)):
        raise CBLError(f"twin control_freq must be a whole number of Hz > 0, got {control_freq!r}")
    f = int(f)
    return f * max(1, -(-MIN_SIM_FREQ // f))


@dataclasses.dataclass(frozen=True)
class TwinDiscrepancy:
    base_offset: tuple = (0.0, 0.0, 0.0)  # m: the robot base's place in the twin, off the nominal origin
    object_offset: tuple = (0.0, 0.0)     # m: the object's start (cube, cabinet) off where the IC puts it
    marker_noise: float = 0.0             # grey levels: std of Gaussian noise on every camera pixel
    friction_scale: float = 1.0           # times the object's friction coefficients
    mass_scale: float = 1.0               # times the object's mass
    latency_steps: int = 0                # control periods between a command and its execution

    def __post_init__(self):
        for name, n in (("base_offset", 3), ("object_offset", 2)):
            v = np.asarray(getattr(self, name), float).reshape(-1)
            if v.shape != (n,) or not np.all(np.isfinite(v)):
                raise CBLError(f"twin {name} must be {n} finite numbers (m), got {getattr(self, name)!r}")
            object.__setattr__(self, name, tuple(float(x) for x in v))
        for name in ("friction_scale", "mass_scale"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise CBLError(f"twin {name} must be a positive number, got {getattr(self, name)!r}")
        if not (np.isfinite(self.marker_noise) and self.marker_noise >= 0):
            raise CBLError(f"twin marker_noise must be >= 0 grey levels, got {self.marker_noise!r}")
        if int(self.latency_steps) != self.latency_steps or self.latency_steps < 0:
            raise CBLError(f"twin latency_steps must be a whole number >= 0, got {self.latency_steps!r}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# The discrepancies of the Table II analogue (the minimum, each a little past it):
# the base 1.1 cm off, the cube 1 cm back from where the IC says (a longer push), pixel noise,
# 30% less friction and 30% more mass on the cube, one control period of latency.
TABLE_II = TwinDiscrepancy(base_offset=(0.008, 0.008, 0.0), object_offset=(-0.01, 0.0), marker_noise=3.0,
                           friction_scale=0.7, mass_scale=1.3, latency_steps=1)


def _matrix(raw_pose) -> np.ndarray:
    p = np.asarray(raw_pose, float).reshape(-1)
    return sapien.Pose(p[:3], p[3:7]).to_transformation_matrix().astype(float)


class TwinWorld:
    """The stand-in scene. `reset(ic_seed)` samples the task's IC from `ic_seed` and then
    puts the discrepancies on it; `camera()` makes its camera; `truth()` is the ground truth
    the bridge's report compares perception with."""

    def __init__(self, task: str, discrepancy: TwinDiscrepancy = TwinDiscrepancy(), seed: int = 0,
                 dictionary: str = "DICT_4X4_50", control_freq: int | None = None):
        from actors.envs import make_env

        self.layout = scene_for(task)
        self.task, self.discrepancy, self.seed, self.dictionary = task, discrepancy, seed, dictionary
        # `control_freq` (Hz): one `step` per period of that rate instead of the task's 20 Hz
        # (the UR emulator steps the twin once per servo period: 125 or 500 Hz). The physics
        # then runs at `sim_freq_for(control_freq)`, a whole number of sub-steps per period.
        kwargs = {}
        if control_freq is not None:
            kwargs["sim_config"] = dict(sim_freq=sim_freq_for(control_freq), control_freq=int(control_freq))
        self.env = make_env(task, control_mode="pd_joint_pos", obs_mode="none", **kwargs)
        self.u = self.env.unwrapped
        self.mounts = self.layout.mounts
        self.time = 0.0
        self.period = 1.0 / self.u.control_freq
        self._camera = None
        self.last_info = None

    # ------------------------------------------------------------------ the scene
    def reset(self, ic_seed: int) -> dict:
        """The episode's scene: the IC of `ic_seed`, then the discrepancies. Returns the IC
        as the twin made it (the truth)."""
        d = self.discrepancy
        self.env.reset(seed=ic_seed)
        ic = {**self.layout.twin_ic(self.u, d.object_offset), "robot_base": list(d.base_offset),
              "robot_qpos": self.qpos().tolist()}
        _, info = self.env.reset(seed=ic_seed, options={"initial_condition": ic})
        body = self.layout.twin_object(self.u)
        if not hasattr(self, "_nominal_mass"):
            m = body.collision_shapes[0].physical_material
            self._nominal_mass = body.mass
            self._nominal_friction = (m.static_friction, m.dynamic_friction, m.restitution)
        body.mass = self._nominal_mass * d.mass_scale
        sf, df, rest = self._nominal_friction
        material = sapien.physx.PhysxMaterial(sf * d.friction_scale, df * d.friction_scale, rest)
        for shape in body.collision_shapes:
            shape.set_physical_material(material)
        # The twin's clock runs on across episodes (the watchdog and the protective-stop
        # window read it); between two episodes someone puts the scene back.
        self.last_info = info
        self.time += RESET_SECONDS
        return ic

    def step(self, q_target: np.ndarray) -> dict:
        _, _, _, _, info = self.env.step(np.asarray(q_target, np.float32))
        self.time += self.period
        self.last_info = info
        return info

    def step_servo(self, q_target: np.ndarray) -> bool:
        """One period of a UR's servo rate (`cbl ursim`: 125 or 500 Hz): ManiSkill's
        `BaseEnv.step` less its evaluation, observation and reward, which nobody reads at
        that rate and which took 40% of the period's work; only the arm-contact check. The
        task's `evaluate` runs when `success` or `collision` is read. True on a contact."""
        u = self.u
        now = u.step_servo_action(np.asarray(q_target, np.float32))
        self.time += self.period
        self.last_info = None
        return bool(now[0])

    def _info(self) -> dict | None:
        if self.last_info is None and self.u.elapsed_steps[0] > 0:
            self.last_info = self.u.evaluate()
        return self.last_info

    def qpos(self) -> np.ndarray:
        return self.u.agent.robot.get_qpos()[0].cpu().numpy().astype(float)

    @property
    def success(self) -> bool:
        info = self._info()
        return bool(info["success"]) if info is not None else False

    @property
    def collision(self) -> bool:
        info = self._info()
        return bool(info["collision"]) if info is not None else False

    # ------------------------------------------------------------------ ground truth
    def body_pose(self, role: str) -> np.ndarray:
        """4x4 world pose of the body a marker role is mounted on."""
        u = self.u
        body = {"base": u.agent.robot, "end_effector": u.agent.flange, **self.layout.twin_bodies(u)}[role]
        return _matrix(body.pose.raw_pose[0].cpu().numpy())

    def truth(self) -> dict:
        """{role: 4x4 pose of its body in the robot's base frame}."""
        T_base_world = np.linalg.inv(self.body_pose("base"))
        return {role: T_base_world @ self.body_pose(role) for role in MARKER_IDS}

    def marker_spec(self) -> dict:
        """The twin's M.yaml contents (bridge.aruco_files.load_markers reads them)."""
        spec = {"dictionary": self.dictionary}
        for role, (local, length, _) in self.mounts.items():
            spec[role] = {"id": MARKER_IDS[role], "length": length}
        base_local = self.mounts["base"][0]
        spec["base"]["pose_in_base"] = base_local.tolist()
        return spec

    def camera(self, **kwargs):
        """The twin's camera, made on the first call: `kwargs` go to TwinCamera (e.g.
        `clock=time.monotonic` for stamps in wall-clock time instead of the twin's clock)."""
        from .twin_camera import TwinCamera

        if self._camera is None:
            mounts = {MARKER_IDS[role]: ((lambda r=role: self.body_pose(r)), local, length, quiet)
                      for role, (local, length, quiet) in self.mounts.items()}
            self._camera = TwinCamera(self.u.scene.sub_scenes[0], mounts, self.layout.camera_eye,
                                      self.layout.camera_target, self.dictionary,
                                      marker_noise=self.discrepancy.marker_noise,
                                      **{"clock": lambda: self.time, "seed": self.seed, **kwargs})
        return self._camera

    def close(self) -> None:
        self.env.close()


class TwinRobot(RobotBackend):
    """The UR5 of the twin, behind the bridge's robot interface (see the module docstring)."""

    lock_step = True

    def __init__(self, world: TwinWorld):
        self.world = world
        self.period = world.period
        self.controller = {"model": "twin", "version": None, "frequency": 1.0 / world.period}
        self.max_step_mm = 0.0
        self._held, self._open = False, False
        self._queue = collections.deque()
        self._q_target = None
        self.protective_stops = 0
        self._stopped_in_contact = False

    def connect(self) -> None:
        self._open = True
        self.sync()

    def sync(self) -> None:
        """Forget queued targets (a new episode): the robot holds where the twin put it."""
        self._queue.clear()
        self._q_target = self._running = self.world.qpos()
        self._stopped_in_contact = False

    def _check_open(self) -> None:
        if not self._open:
            raise CBLError("the twin robot is not connected")

    def joint_positions(self) -> np.ndarray:
        self._check_open()
        return self.world.qpos()

    def tcp_pose(self) -> np.ndarray:
        """tool0 in the base frame from the joints, as the UR controller reports it."""
        return kin.fk(self.joint_positions())

    def protective_stopped(self) -> bool:
        return self._stopped_in_contact

    def commanded_pose(self) -> np.ndarray:
        self._check_open()
        return kin.fk(self._q_target)

    def servo_to(self, pose) -> bool:
        self._check_open()
        if self._held or self._stopped_in_contact:
            return False
        q, ok = kin.nearest_ik(as_pose(pose), self._q_target)
        if not bool(ok):
            raise CBLError("no IK solution for the pose")
        step = np.linalg.norm(kin.fk(q)[:3] - kin.fk(self._q_target)[:3])
        self.max_step_mm = max(self.max_step_mm, 1000.0 * float(step))
        self._q_target = np.asarray(q, float)
        self._queue.append(self._q_target.copy())
        # the target sent `latency_steps` periods ago runs; until there is one, the last
        if len(self._queue) > self.world.discrepancy.latency_steps:
            self._running = self._queue.popleft()
        self._step(self._running)
        return True

    def _step(self, target) -> None:
        self.world.step(target)
        if self.world.collision and not self._stopped_in_contact:
            self._stopped_in_contact = True
            self.protective_stops += 1
            if self.on_event is not None:
                self.on_event("protective_stop", "arm contact in the twin")

    def stop(self) -> None:
        """Hold now: queued targets are dropped and the robot keeps its current joints."""
        self._held = True
        self._queue.clear()
        if self._open:
            self._q_target = self._running = self.world.qpos()

    def hold(self) -> None:
        """One control period holding still (the bridge's time passes while it waits)."""
        self._step(self._running)

    def resume(self) -> bool:
        if self._stopped_in_contact:
            return False
        self._held = False
        return True

    def close(self) -> None:
        self._open = False
