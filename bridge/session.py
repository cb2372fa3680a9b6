"""The bridge's episodes (paper section IV-C): perceive, mirror, refine, execute, batch
after batch, with every command through the safety monitor.

An episode:
1. (twin) the twin samples its IC and puts its discrepancies on it; the robot holds while
   the camera takes `settle_pictures` pictures, which fill the marker tracks; then the
   tool eases to the skill's first pose (`_move_to`);
2. the perceived bodies and the robot's joints set the mirror's scene (bridge.mirror);
3. the few-shot refinement runs there for up to `refine_episodes` episodes, from pi-hat;
4. for each of the nu batches: s from the mirror set to the perceived state of the moment,
   delta theta from the (refined) policy, the batch's poses from f_(theta + delta theta)
   eased into the running trajectory (SkillRefinementEnv.junction_poses) and slowed down
   where it would pass the speed limits (`_within_speed`), the batch checked
   by the safety monitor and executed pose by pose, a picture every `picture_every`
   control periods, the watchdog ticking every period.
Every picture that shows the tool marker is checked against the joints (`_hand_eye`).
Time: every skill step is one skill period (`SKILL_PERIOD`, the tasks' 20 Hz). On the twin
a step is itself one period of the twin's physics (lock step: reproducible and as fast as
the physics); on a robot in wall-clock time the same loop waits for each step's deadline
(`Pacer`), so the executed timing follows the mirror's; `timing_ratio` reports it.
A refused pose ends the episode as the constraint's violation does in simulation; a hold
(stale markers, a protective stop) waits up to `hold_periods` for the markers to be fresh
and the robot free again, then ends the episode. The refinement runs on the bridge's own
CPU before the first batch; its time is reported per batch executed.
"""
from __future__ import annotations

import collections
import dataclasses
import time

import numpy as np

from actors.pose_controller import CONTROL_FREQ
from cbl_core import ur5_kinematics as kin
from cbl_core.refinement import ThetaRefinement

from .aruco import MarkerFilter, rotation_angle
from .perception import REQUIRED_ROLES


# The bridge slows a batch down to stay under this share of the monitor's speed limits.
SPEED_MARGIN = 0.9
# Pictures in a row whose tool marker disagrees with the joints before the bridge stops:
# one bad detection is noise, three (0.3 s at a picture every 0.1 s) are a moved camera.
HAND_EYE_PICTURES = 3
# s: how far behind a moving tool the filtered marker track may be: the filter's time
# constant (bridge.perception, 0.05 s) and up to one control period of latency (0.05 s).
HAND_EYE_LAG = 0.1
# Flange readings kept for the hand-eye check: one per command and picture, over a second
# at the skill's 20 Hz, longer than any picture takes to arrive.
FLANGE_TRACK = 64
# Holds in a row one pose may wait out, each followed by an eased return to the path.
RESUME_DEPTH = 3
# s: one skill step, the skill model's control period (what the mirror simulates).
SKILL_PERIOD = 1.0 / CONTROL_FREQ


@dataclasses.dataclass
class BridgeConfig:
    refine_episodes: int = 5     # few-shot refinement episodes in the mirror per episode
    picture_every: int = 2       # control periods between pictures: 10 Hz at the tasks' 20 Hz
    settle_pictures: int = 3     # pictures before the first batch, the robot holding still
    hold_periods: int = 20       # control periods a held robot waits before the episode ends


def _median(values) -> float | None:
    return None if not values else round(float(np.median(values)), 2)


class Pacer:
    """Deadlines one `period` apart on the monotonic clock. `wait()` sleeps until the next;
    a step that ran past it is counted as an overrun and the deadlines start again from
    now, so a late step is never followed by a burst of early ones."""

    def __init__(self, period: float, clock=time.monotonic, sleep=time.sleep):
        self.period, self.clock, self.sleep = float(period), clock, sleep
        self.overruns = 0
        self._next = None

    def wait(self) -> None:
        now = self.clock()
        self._next = now + self.period if self._next is None else self._next + self.period
        if self._next < now:
            self.overruns += 1
            self._next = now
        else:
            self.sleep(self._next - now)

    def restart(self) -> None:
        self._next = None


class BridgeSession:
    """`world`: the twin's scene (lock step, ground truth); `scene`: on a robot in wall-clock
    time, who puts the scene back between episodes and, where it can, says how an episode
    ended (bridge.scene_operator: a person at the cell, or `cbl ursim`'s scene)."""

    def __init__(self, robot, camera, perception, mirror, monitor, world=None, config=BridgeConfig(), scene=None):
        self.robot, self.camera, self.perception, self.mirror = robot, camera, perception, mirror
        self.monitor, self.world, self.config, self.scene = monitor, world, config, scene
        self.period = SKILL_PERIOD
        self.pacer = None if robot.lock_step else Pacer(self.period)
        self.max_age = monitor.limits.marker_max_age
        self._reset_hand_eye()

    _resumes = 0  # the monitor's resume count when this motion last started from where the robot stood

    def _reset_hand_eye(self) -> None:
        self._hand_eye_errors, self._hand_eye_over, self._hand_eye_fault, self._last_flange = [], 0, None, None
        self._flange_track = collections.deque(maxlen=FLANGE_TRACK)

    def _track_flange(self) -> np.ndarray:
        """The flange from the joints now, kept with its time: pictures arrive late, and each
        is checked against where the robot was when it was taken."""
        now, flange = self._now(), kin.fk_matrix(self.robot.joint_positions())[:3, 3]
        self._flange_track.append((now, flange))
        return flange

    def _flange_at(self, stamp: float):
        """The tracked flange at `stamp`, interpolated; the oldest or newest past either end."""
        track = self._flange_track
        if not track:
            return None
        for (t0, f0), (t1, f1) in zip(list(track)[:-1], list(track)[1:]):
            if t0 <= stamp <= t1:
                return f0 + (f1 - f0) * ((stamp - t0) / (t1 - t0) if t1 > t0 else 0.0)
        return track[0][1] if stamp < track[0][0] else track[-1][1]

    # ------------------------------------------------------------------ time and pictures
    def _now(self) -> float:
        return self.monitor.clock()

    def _wait_one_period(self) -> None:
        """One skill period passes with the robot holding still."""
        if self.robot.lock_step:
            self.robot.hold()
        else:
            self.pacer.wait()

    def _outcome(self) -> tuple:
        """(success, collision) now, where the scene can say; else (None, None)."""
        if self.world is not None:
            return bool(self.world.success), bool(self.world.collision)
        if self.scene is not None:
            status = self.scene.status()
            if status:
                return status.get("success"), status.get("collision")
        return None, None

    def _ended(self) -> bool:
        success, collision = self._outcome()
        return bool(success) or bool(collision)

    def _picture(self, errors: dict) -> None:
        image, stamp = self.camera.read()
        self._hand_eye(self.perception.update(image, stamp), stamp)
        now = self._now()
        self.monitor.feed_markers(now, self.perception.ages(now))
        if self.world is not None:  # perception against the twin's ground truth
            truth = self.world.truth()
            bodies = self.perception.bodies(now, self.max_age)
            if "base" in bodies:  # the base is the frame itself: its error is the camera's place
                T_world_cam = np.linalg.inv(self.camera.T_cam_world())
                truth["camera_to_base"] = np.linalg.inv(self.world.body_pose("base")) @ T_world_cam
                bodies["camera_to_base"] = self.perception.T_base_cam(now, self.max_age)
                del bodies["base"]
            for role, T in bodies.items():
                errors.setdefault(role, {"mm": [], "xy_mm": [], "deg": []})
                errors[role]["mm"].append(1000.0 * float(np.linalg.norm(T[:3, 3] - truth[role][:3, 3])))
                errors[role]["xy_mm"].append(1000.0 * float(np.linalg.norm(T[:2, 3] - truth[role][:2, 3])))
                errors[role]["deg"].append(float(np.degrees(rotation_angle(T[:3, :3], truth[role][:3, :3]))))

    def _hand_eye(self, seen, stamp: float) -> None:
        """The tool marker against the robot's own reading, in every picture that shows it:
        the flange it puts in the base frame against the flange of the joints at the
        picture's capture time (`_flange_at`; on a robot in wall-clock time a picture arrives
        100 ms or more after it was taken, 2.5 cm at full speed). A camera-to-base transform or a marker that moved would put every
        perceived body off by as much. The filtered track lags a moving tool, so the limit
        grows by the tool's speed times HAND_EYE_LAG. HAND_EYE_PICTURES pictures in a row
        over it end the episode (`_command` returns the reason); the run log records it."""
        now = self._now()
        self._track_flange()
        flange = self._flange_at(stamp)
        last, self._last_flange = self._last_flange, (stamp, flange)
        speed = 0.0 if last is None or stamp <= last[0] else float(np.linalg.norm(flange - last[1])) / (stamp - last[0])
        ee = self.perception.bodies(now, self.max_age).get("end_effector") if "end_effector" in seen else None
        if ee is None:
            return
        err = float(np.linalg.norm(ee[:3, 3] - flange))
        self._hand_eye_errors.append(err)
        limit = self.monitor.limits.max_hand_eye_error + speed * HAND_EYE_LAG
        self._hand_eye_over = self._hand_eye_over + 1 if err > limit else 0
        if self._hand_eye_over >= HAND_EYE_PICTURES and self._hand_eye_fault is None:
            self._hand_eye_fault = (
                f"hand-eye: the tool marker put the flange {1000 * err:.0f} mm from where the joints put it "
                f"(> {1000 * limit:.0f} mm) in {HAND_EYE_PICTURES} pictures in a row: recalibrate the camera "
                "or remount the marker")
            self.monitor.log.write("refused", reason=self._hand_eye_fault)

    def _scene(self, errors: dict, first: dict | None = None):
        """The mirror's IC from the freshest perception, waiting (holding) for it if need be;
        `first`, the episode's first IC (SimMirror.scene_ic)."""
        for _ in range(self.config.hold_periods + 1):
            bodies = self.perception.bodies(self._now(), self.max_age)
            if all(r in bodies for r in REQUIRED_ROLES):
                return self.mirror.scene_ic(bodies, self.robot.joint_positions(), first)
            self._wait_one_period()
            self._picture(errors)
        return None

    def _command(self, pose, errors: dict, stats: dict, depth: int = 0) -> str | None:
        """Send one pose, waiting out a hold; the reason it could not go, else None. After a
        hold the robot stands where it stopped, short of the path: it eases back to `pose`
        from rest (`_move_to`) instead of jumping into the path's speed."""
        if self._hand_eye_fault is not None:
            return self._hand_eye_fault
        for _ in range(self.config.hold_periods + 1):
            self.monitor.tick(self._now())
            if self.monitor.holding is None and self.monitor.resumes != self._resumes:
                # A hold ended since the last command (here, or in the watchdog's thread): the
                # robot restarted from where it stopped, short of the path.
                if depth >= RESUME_DEPTH:
                    return f"held: {RESUME_DEPTH} holds in a row"
                self._resumes = self.monitor.resumes
                return self._move_to(pose, errors, stats, depth + 1)
            if self.monitor.command(pose, self.period):
                self._track_flange()
                if not self.robot.lock_step:
                    self.pacer.wait()  # the waypoint is the robot's target one period from now
                return None
            held = self.monitor.holding
            if held is None:
                return "refused"
            stats["held_periods"] += 1
            if self._outcome()[1]:
                return "protective stop"
            self._wait_one_period()
            self._picture(errors)
        return f"held: {self.monitor.holding}"

    def _released(self, errors: dict, stats: dict) -> str | None:
        """Wait out a hold (stale markers after the refinement, a stop) with pictures, up to
        hold_periods; the hold's reason if it lasts, else None."""
        for _ in range(self.config.hold_periods):
            self.monitor.tick(self._now())
            if self.monitor.holding is None:
                return None
            stats["held_periods"] += 1
            self._wait_one_period()
            self._picture(errors)
        self.monitor.tick(self._now())
        return None if self.monitor.holding is None else f"held: {self.monitor.holding}"

    def _within_speed(self, poses: np.ndarray) -> np.ndarray:
        """The batch's path, slowed down uniformly where the skill would go faster or
        accelerate harder than SPEED_MARGIN of the monitor's limits (a refined skill may: the
        mirror does not know them). The path is resampled linearly between the skill's
        poses, so a change of velocity at one of them still happens within one step: slowing
        down by a factor divides the speeds and these accelerations by it (a smooth path's
        by its square)."""
        L, dt = self.monitor.limits, self.period
        dpos, drot = kin.pose_distance(poses[:-1], poses[1:])
        acc = np.linalg.norm(np.diff(poses[:, :3], n=2, axis=0), axis=1) / dt ** 2
        factor = max(float(np.max(dpos, initial=0.0)) / (SPEED_MARGIN * L.max_speed * dt),
                     float(np.max(drot, initial=0.0)) / (SPEED_MARGIN * L.max_angular_speed * dt),
                     float(np.max(acc, initial=0.0)) / (SPEED_MARGIN * L.max_acceleration), 1.0)
        if factor == 1.0:
            return poses
        t = np.linspace(0.0, len(poses) - 1, int(np.ceil((len(poses) - 1) * factor)) + 1)
        i = np.minimum(t.astype(int), len(poses) - 2)
        return kin.interpolate_poses(poses[i], poses[i + 1], t - i)

    def _hold_for(self, seconds: float, errors: dict) -> None:
        """Hold still for `seconds` (at least three periods, so the next batch starts from
        rest), taking pictures as during motion."""
        for i in range(max(3, int(np.ceil(seconds / self.period)))):
            self._wait_one_period()
            if (i + 1) % self.config.picture_every == 0:
                self._picture(errors)

    def _move_to(self, target, errors: dict, stats: dict, depth: int = 0) -> str | None:
        """Ease the tool from where it is commanded to be to `target` (smoothstep), slowly
        enough that the peak speed and acceleration stay at half the limits: the skill's
        first pose is seldom exactly where the robot stands."""
        L, dt = self.monitor.limits, self.period
        self._resumes = self.monitor.resumes
        start = self.robot.commanded_pose()
        d, angle = (float(np.ravel(x)[0]) for x in kin.pose_distance(start[None], np.asarray(target, float)[None]))
        steps = max(2, int(np.ceil(max(3.0 * d / (L.max_speed * dt), 3.0 * angle / (L.max_angular_speed * dt),
                                       np.sqrt(12.0 * d / L.max_acceleration) / dt))))
        t = np.arange(1, steps + 1) / steps
        for pose in kin.interpolate_poses(start, target, t * t * (3.0 - 2.0 * t)):
            why = self._command(pose, errors, stats, depth)
            if why is not None:
                return why
            stats["steps"] += 1
            if stats["steps"] % self.config.picture_every == 0:
                self._picture(errors)
        return None

    # ------------------------------------------------------------------ one episode
    def episode(self, ic_seed: int | None = None) -> dict:
        t_start, cfg, log = time.perf_counter(), self.config, self.monitor.log
        before = {k: log.counts.get(k, 0) for k in ("refused", "stop", "protective_stop", "robot_hold")}
        servo_false_before = self.robot.servo_false
        # An abort in the watchdog's or the servo loop's thread since the last episode ends
        # the run with its reason (the robot it closed can no longer be synchronised).
        self.monitor.raise_if_aborted()
        if self.world is not None:
            self.world.reset(ic_seed)
        elif self.scene is not None:
            self.scene.reset(ic_seed)
        self.robot.sync()
        self.robot.max_step_mm = 0.0
        if self.pacer is not None:
            self.pacer.restart()
        self.perception.filter = MarkerFilter(self.perception.filter.time_constant)
        self._reset_hand_eye()
        errors, stats = {}, {"held_periods": 0, "steps": 0, "executed_s": 0.0, "mirror_s": 0.0}
        for _ in range(cfg.settle_pictures):
            self._wait_one_period()
            self._picture(errors)
        if not self.robot.lock_step:
            self.robot.sync()  # the controller's state from after the scene was put back
        env = self.mirror.env
        ic, refine, refine_s, batches = None, None, 0.0, 0
        end = None if self.monitor.holding is None else f"held: {self.monitor.holding}"
        if end is None:
            end = self._move_to(env.batch_poses(0, env.refinement.base)[0], errors, stats)
        if end is None:
            ic = self._scene(errors)
            end = "scene not seen" if ic is None else None
        if ic is not None:
            self.monitor.envelope = self.mirror.constraint
            t = time.perf_counter()
            refine = self.mirror.refine(ic, cfg.refine_episodes)
            refine_s = time.perf_counter() - t
            # The robot held still while the bridge refined: on the twin that time passes now
            # (on hardware it has passed); then it starts from rest.
            self._hold_for(refine_s if self.robot.lock_step else 0.0, errors)
            theta = ThetaRefinement(env.model, env.config.delta)
            theta.reset()
            for b in range(env.config.batches):
                ic_now = ic if b == 0 else self._scene(errors, ic)
                if ic_now is None:
                    end = "scene lost"
                    break
                obs = self.mirror.observe(ic_now, b, theta.progress())
                self.monitor.envelope = self.mirror.constraint
                before_theta = theta.theta.copy()
                theta.apply(self.mirror.act(obs))
                poses = self._within_speed(env.junction_poses(b, theta.theta, before_theta))
                end = self._released(errors, stats)
                if end is None and self.monitor.resumes != self._resumes:
                    # The robot stopped short of the path and restarted from where it stands:
                    # back to the batch's first pose from rest, then the batch (checked from there).
                    end = self._move_to(poses[0], errors, stats)
                if end is not None:
                    break
                allowed, reason = self.monitor.check_batch(poses, self.period)
                batches += 1
                t_batch, executed = self._now(), 0
                for pose in poses[:allowed]:
                    why = self._command(pose, errors, stats)
                    if why is not None:
                        end = why
                        break
                    stats["steps"] += 1
                    executed += 1
                    if stats["steps"] % cfg.picture_every == 0:
                        self._picture(errors)
                    if self._ended():
                        break
                if executed:  # the batch's time against the mirror's for the same steps
                    stats["executed_s"] += self._now() - t_batch
                    stats["mirror_s"] += executed * self.period
                if self._ended():
                    break
                if end is None and allowed < len(poses):
                    end = f"refused: {reason}"
                if end is not None:
                    break
        counts = {k: log.counts.get(k, 0) - v for k, v in before.items()}
        success, collision = self._outcome()
        return {
            "ic_seed": ic_seed,
            "success": None if success is None else bool(success),
            "collision": None if collision is None else bool(collision),
            "refusals": counts["refused"], "watchdog_stops": counts["stop"],
            "protective_stops": counts["protective_stop"], "robot_holds": counts["robot_hold"],
            "servo_false": self.robot.servo_false - servo_false_before,
            "max_step_mm": round(float(self.robot.max_step_mm), 3),
            "executed_s": round(stats["executed_s"], 3), "mirror_s": round(stats["mirror_s"], 3),
            "timing_ratio": round(stats["executed_s"] / stats["mirror_s"], 4) if stats["mirror_s"] else None,
            "ended_by": end, "batches": batches,
            "steps": stats["steps"], "held_periods": stats["held_periods"],
            "refinement": None if refine is None else {
                "episodes": len(refine["success_by_episode"]), "zero_shot": refine["zero_shot"],
                "success_by_episode": refine["success_by_episode"]},
            "hand_eye_mm": _median([1000.0 * e for e in self._hand_eye_errors]),
            "hand_eye_max_mm": (round(1000.0 * max(self._hand_eye_errors), 2) if self._hand_eye_errors else None),
            "refinement_seconds": round(refine_s, 2),
            "refinement_seconds_per_batch": round(refine_s / batches, 2) if batches else None,
            "perception_error": {role: {"median_mm": _median(e["mm"]), "median_xy_mm": _median(e["xy_mm"]),
                                        "median_deg": _median(e["deg"])}
                                 for role, e in sorted(errors.items())},
            "seconds": round(time.perf_counter() - t_start, 2),
        }
