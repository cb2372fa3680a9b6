"""The emulated UR controller's state and motion: what `cbl ursim`'s servers read and act on.

Pure numpy, no sockets. The real-time loop (cbl.ursim.server) calls `step()` once per
servo period (8 ms on the CB-series UR5, 2 ms on the e-Series UR5e); everything else
(RTDE input packages, the dashboard, the control script's emulation) calls the methods
below under `lock`.

The servo model (servoj, and servol after IK): the commanded joints pass a first-order
lookahead smoother with time constant tau = lookahead_time, then a proportional tracker of
bandwidth `gain`: q_target += (smoothed - q_target) * min(1, gain * dt), each joint's step
clipped to the speed limit (3.14 rad/s). So the target (and with a KinematicPlant the
actual) TCP trails the commanded pose by about lookahead_time + 1/gain, first order, like
a real UR's. A servo target is held while no new one comes, as servoj holds its last.
"""
from __future__ import annotations

import logging
import threading

import numpy as np

from cbl_core import ur5_kinematics as K

from .kinematics import MODELS, Arm

log = logging.getLogger("cbl.ursim.controller")

# RTDE runtime_state codes
STOPPING, STOPPED, PLAYING, PAUSING, PAUSED, RESUMING = range(6)
# robot_mode codes used here
POWER_OFF, IDLE, RUNNING = 3, 5, 7
# safety_mode codes
NORMAL, PROTECTIVE_STOP, SAFEGUARD_STOP, ROBOT_EMERGENCY_STOP, FAULT = 1, 3, 5, 7, 9
JOINT_SPEED_LIMIT = 3.14  # rad/s, the servo tracker's clip
STOP_DECEL = 4.0  # rad/s^2: how a pause, a stop or a watchdog expiry brakes the joints


def _speed(T0, T1, h) -> np.ndarray:
    """TCP twist (linear, angular in the base frame) between two poses h seconds apart."""
    rot = K.matrix_to_axis_angle(T1[:3, :3] @ T0[:3, :3].T)
    return np.concatenate([(T1[:3, 3] - T0[:3, 3]) / h, rot / h])


class URController:
    def __init__(self, plant, model: str = "ur5", tcp_offset=None, hand=None):
        if model not in MODELS:
            raise ValueError(f"unknown model {model!r}; choose one of: {', '.join(MODELS)}")
        self.model = MODELS[model]
        self.dt = 1.0 / self.model.frequency
        self.plant = plant
        plant.period = self.dt
        self.arm = Arm(self.model, tcp_offset if tcp_offset is not None else (0.0,) * 6)
        self.hand = hand  # teach mode: a callable hand(t) -> q (a person guiding the arm)
        self.lock = threading.RLock()
        self.tick = 0
        self.q_target = plant.joints()
        self.qd_target = np.zeros(6)
        self.runtime_state = STOPPED
        self.robot_mode = RUNNING
        self.safety_mode = NORMAL
        self.protective = self.safeguard = self.estop = False
        self.program = None           # the running program: an object with step(controller)
        self.program_source = None    # what `play` restarts once it has stopped
        self.pause_reason = None
        self.in_int, self.in_double = [0] * 48, [0.0] * 48
        self.out_int, self.out_double = [0] * 48, [0.0] * 48
        self.in_bits = self.out_bits = 0
        self.speed_slider = 1.0
        self.motion = "hold"  # hold | servo | stop | move | speed | teach
        self.decel = STOP_DECEL
        self.servo_cmd = self.smoothed = None
        self._servo_l_key = None
        self.lookahead, self.gain = 0.1, 300.0
        self.move_plan = None
        self.speed_cmd, self.speed_acc = np.zeros(6), 1.0
        self.watchdog = None          # (variable, min_frequency, action)
        self.last_write: dict = {}    # input variable -> time of its last RTDE write
        self.stats = {"servo_commands": 0, "watchdog_expiries": 0, "protective_stops": 0,
                      "ik_failures": 0, "max_tcp_step_mm": 0.0}

    # ------------------------------------------------------------------ time and state
    @property
    def time(self) -> float:
        return self.tick * self.dt

    def snapshot(self) -> dict:
        """Everything the RTDE outputs carry, as of now."""
        with self.lock:
            q, qd = self.plant.joints(), self.plant.joint_speeds()
            # one batched FK: the poses and, a millisecond ahead, the speeds
            h = 1e-3
            T = self.arm.fk_matrix(np.stack([q, self.q_target, q + h * qd, self.q_target + h * self.qd_target]))
            P = K.matrix_to_pose(T)
            pose, tpose = P[0], P[1]
            return {
                "timestamp": self.time, "actual_q": q, "actual_qd": qd,
                "target_q": self.q_target.copy(), "target_qd": self.qd_target.copy(),
                "actual_TCP_pose": pose, "target_TCP_pose": tpose,
                "actual_TCP_speed": _speed(T[0], T[2], h), "target_TCP_speed": _speed(T[1], T[3], h),
                "runtime_state": self.runtime_state, "robot_mode": self.robot_mode,
                "safety_mode": self.safety_mode, "safety_status": self.safety_mode,
                "safety_status_bits": self.safety_status_bits(), "robot_status_bits": self.robot_status_bits(),
                "speed_scaling": self.speed_slider if self.runtime_state == PLAYING else 0.0,
                "target_speed_fraction": self.speed_slider, "joint_mode": (255,) * 6,
                "actual_main_voltage": 48.0, "actual_robot_voltage": 48.0, "joint_temperatures": (30.0,) * 6,
                "input_int": list(self.in_int), "input_double": list(self.in_double),
                "output_int": list(self.out_int), "output_double": list(self.out_double),
                "input_bits": self.in_bits, "output_bits": self.out_bits,
            }

    def safety_status_bits(self) -> int:
        b = 0
        if self.safety_mode == NORMAL:
            b |= 1 << 0
        if self.protective:
            b |= 1 << 2
        if self.safeguard:
            b |= 1 << 4
        if self.estop:
            b |= 1 << 6 | 1 << 7
        if self.protective or self.estop or self.safeguard:
            b |= 1 << 10
        return b

    def robot_status_bits(self) -> int:
        b = 1 if self.robot_mode != POWER_OFF else 0
        if self.runtime_state == PLAYING:
            b |= 1 << 1
        return b

    @property
    def program_running(self) -> bool:
        return self.runtime_state == PLAYING

    # ------------------------------------------------------------------ RTDE inputs
    def write_inputs(self, values: dict) -> None:
        """An RTDE input data package: registers and the speed slider. Each write also
        feeds the RTDE watchdog of its variable, as on the real controller."""
        from .rtde_fields import register
        with self.lock:
            # servoj/servol packages (command 11/24 in ur-rtde's command register, 0 or 24
            # with the upper range): what `ursim stats` reports as servo commands received
            if values.get("input_int_register_0", values.get("input_int_register_24")) in (11, 24):
                self.stats["servo_commands"] += 1
            for name, v in values.items():
                self.last_write[name] = self.time
                reg = register(name)
                if reg and reg[1] == "int":
                    self.in_int[reg[2]] = int(v)
                elif reg and reg[1] == "double":
                    self.in_double[reg[2]] = float(v)
                elif reg and reg[1] == "bit":
                    self.in_bits = self.in_bits & ~(1 << reg[2]) | (int(bool(v)) << reg[2])
                elif name == "speed_slider_fraction" and values.get("speed_slider_mask", 0):
                    self.speed_slider = float(np.clip(v, 0.0, 1.0))

    # ------------------------------------------------------------------ the program
    def start_program(self, program, source=None) -> None:
        with self.lock:
            self.program, self.program_source = program, source
            self.out_int, self.out_double = [0] * 48, [0.0] * 48
            self.watchdog = None
            self.runtime_state = PLAYING if self._may_run() else STOPPED

    def _may_run(self) -> bool:
        return not (self.protective or self.estop) and self.robot_mode == RUNNING

    def stop_program(self, reason: str = "stop") -> None:
        """The program ends (stopScript, dashboard stop, watchdog, a fault): the joints brake."""
        with self.lock:
            if self.program is not None:
                log.info("program stopped: %s", reason)
            self.program = None
            self.watchdog = None
            self.runtime_state = STOPPED
            self.out_int[0] = 0
            self._brake()

    def pause(self, reason: str = "pause") -> bool:
        with self.lock:
            if self.runtime_state not in (PLAYING, RESUMING):
                return False
            self.runtime_state, self.pause_reason = PAUSING, reason
            self._brake()
            return True

    def play(self) -> bool:
        """Resume a paused program, or restart the last one from its start."""
        with self.lock:
            if not self._may_run() or self.safeguard:
                return False
            if self.runtime_state in (PAUSED, PAUSING):
                self.runtime_state, self.pause_reason = RESUMING, None
                return True
            if self.runtime_state == STOPPED and self.program_source is not None:
                self.start_program(self.program_source(), self.program_source)
                return True
            return self.runtime_state == PLAYING

    def _brake(self, decel: float = STOP_DECEL) -> None:
        if self.motion not in ("hold",):
            self.motion, self.decel = "stop", decel
        self.servo_cmd = None
        self.move_plan = None

    # ------------------------------------------------------------------ motion commands
    def servo_j(self, q, lookahead: float = 0.1, gain: float = 300.0) -> None:
        with self.lock:
            if self.motion != "servo":
                self.motion, self.smoothed = "servo", self.q_target.copy()
            self.servo_cmd = np.asarray(q, float).copy()
            # URScript's ranges: lookahead_time 0.03-0.2 s, gain 100-2000
            self.lookahead = float(np.clip(lookahead, 0.03, 0.2))
            self.gain = float(np.clip(gain, 100.0, 2000.0))

    def servo_l(self, pose, lookahead: float = 0.1, gain: float = 300.0) -> bool:
        with self.lock:
            pose = np.asarray(pose, float)
            key = (pose.tobytes(), self.arm.tcp.tobytes())
            if self.servo_cmd is not None and key == self._servo_l_key:
                q = self.servo_cmd  # the same pose again (a held command): the same joints
            else:
                near = self.servo_cmd if self.servo_cmd is not None else self.q_target
                q = self.arm.ik(pose, near)
                if q is None:
                    self.stats["ik_failures"] += 1
                    return False
                self._servo_l_key = key
            self.servo_j(q, lookahead, gain)
            return True

    def stop_motion(self, decel: float = 10.0) -> None:
        """servoStop / speedStop / stopJ / stopL: brake to rest at `decel` rad/s^2."""
        with self.lock:
            self._brake(max(float(decel), 0.1))

    def speed_j(self, qd, acc: float) -> None:
        with self.lock:
            self.motion, self.speed_cmd, self.speed_acc = "speed", np.asarray(qd, float), max(acc, 0.1)

    def move_l(self, pose, speed: float, acc: float) -> bool:
        """A linear TCP move with a trapezoidal profile; False where the pose is out of reach."""
        with self.lock:
            p0 = self.arm.fk(self.q_target)
            dp, dr = K.pose_distance(p0, np.asarray(pose, float))
            return self._plan("l", p0, np.asarray(pose, float), max(float(dp), float(dr)), speed, acc)

    def move_j(self, q, speed: float, acc: float) -> bool:
        with self.lock:
            dist = float(np.max(np.abs(np.asarray(q, float) - self.q_target)))
            return self._plan("j", self.q_target.copy(), np.asarray(q, float), dist, speed, acc)

    def _plan(self, kind, start, goal, dist, v, a) -> bool:
        if kind == "l" and self.arm.ik(goal, self.q_target) is None:
            self.stats["ik_failures"] += 1
            return False
        v, a = max(float(v), 1e-3), max(float(a), 1e-3)
        t_acc = v / a
        if a * t_acc ** 2 > dist:  # a triangle: never reaches v
            t_acc = np.sqrt(dist / a)
            v = a * t_acc
        duration = 2 * t_acc + max(0.0, dist - a * t_acc ** 2) / v if dist > 0 else 0.0
        self.move_plan = dict(kind=kind, start=start, goal=goal, dist=dist, v=v, a=a,
                              t_acc=t_acc, T=duration, t=0.0)
        self.motion = "move"
        return True

    @property
    def moving(self) -> bool:
        return self.motion == "move"

    def teach_mode(self, on: bool) -> None:
        with self.lock:
            self.motion = "teach" if on else "hold"
            self.servo_cmd = None

    def set_watchdog(self, variable: str, min_frequency: float, action: str = "stop") -> None:
        with self.lock:
            self.watchdog = (variable, float(min_frequency), action)
            self.last_write[variable] = self.time

    # ------------------------------------------------------------------ faults
    def protective_stop(self) -> None:
        """A protective stop (an arm contact, or injected): the joints stop where they are,
        the program ends; `unlock protective stop` and a new program are needed."""
        with self.lock:
            self.protective, self.safety_mode = True, PROTECTIVE_STOP
            self.stats["protective_stops"] += 1
            self._halt()

    def unlock_protective_stop(self) -> bool:
        with self.lock:
            if not self.protective:
                return False
            self.protective = False
            self._refresh_safety_mode()
            return True

    def safeguard_stop(self, on: bool) -> None:
        """Safeguard stop (category 2): brake and pause; released, the program resumes."""
        with self.lock:
            self.safeguard = on
            self._refresh_safety_mode()
            if on:
                self.pause("safeguard")
            elif self.pause_reason == "safeguard" and self.runtime_state in (PAUSING, PAUSED):
                self.runtime_state, self.pause_reason = RESUMING, None

    def emergency_stop(self, on: bool) -> None:
        """Robot emergency stop (category 1, modelled as immediate): the program ends and the
        arm powers off; after release it needs `power on` and `brake release`."""
        with self.lock:
            self.estop = on
            if on:
                self._halt()
                self.robot_mode = POWER_OFF
            self._refresh_safety_mode()

    def _refresh_safety_mode(self) -> None:
        self.safety_mode = (ROBOT_EMERGENCY_STOP if self.estop else PROTECTIVE_STOP if self.protective
                            else SAFEGUARD_STOP if self.safeguard else NORMAL)

    def _halt(self) -> None:
        self.program, self.watchdog, self.runtime_state = None, None, STOPPED
        self.out_int[0] = 0
        self.q_target, self.qd_target = self.plant.joints(), np.zeros(6)
        self.motion, self.servo_cmd, self.move_plan = "hold", None, None

    def power(self, on: bool) -> bool:
        with self.lock:
            if on and self.estop:
                return False
            self.robot_mode = IDLE if on else POWER_OFF
            if not on:
                self._halt()
            return True

    def brake_release(self) -> bool:
        with self.lock:
            if self.robot_mode == POWER_OFF or self.estop:
                return False
            self.robot_mode = RUNNING
            return True

    def reset_scene(self, seed: int) -> dict:
        """The plant's scene put at IC `seed`; the targets resync to its joints (no motion)."""
        with self.lock:
            ic = self.plant.reset_scene(seed)
            self.q_target, self.qd_target = self.plant.joints(), np.zeros(6)
            self.motion, self.servo_cmd, self.move_plan = "hold", None, None
            return ic

    # ------------------------------------------------------------------ one servo period
    def step(self) -> None:
        with self.lock:
            self.tick += 1
            self._check_watchdog()
            if self.runtime_state == PLAYING and self.program is not None:
                self.program.step(self)
            q_prev = self.q_target.copy()
            self._advance()
            self.qd_target = (self.q_target - q_prev) / self.dt
            q_before = self.plant.joints()
            self.plant.step(self.q_target)
            T = self.arm.fk_matrix(np.stack([q_before, self.plant.joints()]))
            step_mm = 1000.0 * float(np.linalg.norm(T[1, :3, 3] - T[0, :3, 3]))
            self.stats["max_tcp_step_mm"] = max(self.stats["max_tcp_step_mm"], step_mm)
            if self.plant.arm_contact() and not self.protective:
                self.protective_stop()
            # transient runtime states last while the joints brake, then settle
            if self.runtime_state == PAUSING and self.motion == "hold":
                self.runtime_state = PAUSED
            elif self.runtime_state == RESUMING:
                self.runtime_state = PLAYING

    def _check_watchdog(self) -> None:
        if self.watchdog is None or self.runtime_state != PLAYING:
            return
        var, freq, action = self.watchdog
        if self.time - self.last_write.get(var, self.time) > 1.0 / freq:
            self.stats["watchdog_expiries"] += 1
            log.warning("RTDE watchdog: no %s update within %.3f s: %s", var, 1.0 / freq, action)
            if action == "pause":
                self.pause("watchdog")
            elif action == "stop":
                self.stop_program("watchdog")
            self.watchdog = None

    def _advance(self) -> None:
        dt, vmax = self.dt, JOINT_SPEED_LIMIT * self.dt
        if self.motion == "servo" and self.servo_cmd is not None:
            self.smoothed += (self.servo_cmd - self.smoothed) * min(1.0, dt / self.lookahead)
            step = (self.smoothed - self.q_target) * min(1.0, self.gain * dt)
            self.q_target = self.q_target + np.clip(step, -vmax, vmax)
        elif self.motion == "stop":
            qd = self.qd_target
            m = float(np.max(np.abs(qd)))
            if m <= self.decel * dt:
                self.motion = "hold"
            else:
                self.q_target = self.q_target + qd * (1.0 - self.decel * dt / m) * dt
        elif self.motion == "speed":
            dv = np.clip(self.speed_cmd - self.qd_target, -self.speed_acc * dt, self.speed_acc * dt)
            qd = np.clip(self.qd_target + dv, -JOINT_SPEED_LIMIT, JOINT_SPEED_LIMIT)
            self.q_target = self.q_target + qd * dt
        elif self.motion == "move":
            self._advance_move()
        elif self.motion == "teach":
            self.q_target = (np.asarray(self.hand(self.time), float) if self.hand is not None
                             else self.plant.joints())

    def _advance_move(self) -> None:
        p = self.move_plan
        p["t"] = min(p["t"] + self.dt * self.speed_slider, p["T"])
        t, ta, a, v, T = p["t"], p["t_acc"], p["a"], p["v"], p["T"]
        if t < ta:
            s = 0.5 * a * t * t
        elif t > T - ta:
            s = p["dist"] - 0.5 * a * (T - t) ** 2
        else:
            s = 0.5 * a * ta * ta + v * (t - ta)
        w = 1.0 if p["dist"] <= 0 or t >= T else min(1.0, s / p["dist"])
        if p["kind"] == "j":
            self.q_target = p["start"] + w * (p["goal"] - p["start"])
        else:
            q = self.arm.ik(K.interpolate_poses(p["start"], p["goal"], w), self.q_target)
            if q is None:
                self.stats["ik_failures"] += 1
                self.stop_program("movel: inverse kinematics failed")
                return
            self.q_target = q
        if t >= T:
            self.motion, self.move_plan = "hold", None
