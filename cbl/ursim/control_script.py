"""A Python emulation of ur-rtde's control script (`rtde_control.script`, as 1.6.5 uploads it).

The real script is URScript the controller runs: a loop, once per period (`sync()`), that
reads a command id from input int register 0 and its arguments from the input int/double
registers the client writes through its RTDE input recipes, and answers through output int
register 0 (1: ready for a command, 2: done with it), output int register 1 (boolean
results), output double registers 0-5 (poses and joints) and output int register 2 (the
async progress word). `ControlScript.step` is one pass of that loop, run by the
controller's real-time loop; a command the real script executes blocking (movel, stopl,
...) keeps the loop in that command for as many periods as the motion takes, as there.

The loop, as the script has it: real-time commands (servoj 11, servol 24, speedj 9, ...)
are processed and answered "ready" at once; any other command is processed once, answered
"done", and not again until the client clears register 0 (command 0), which makes the
script "ready" again. Command 255 (stopScript) ends the program. `use_upper_range_registers`
shifts every register by 24 (the script's reg_offset, injected into its text).

Commands the emulator does not model are logged, counted and answered as the script would
answer them (done, or ready for a real-time one), so the client never hangs.
"""
from __future__ import annotations

import collections
import logging
import re

import numpy as np

from cbl_core import ur5_kinematics as K

log = logging.getLogger("cbl.ursim.control_script")

# the ids the script's main loop treats as real-time (process, then signal ready)
REALTIME = {24, 11, 9, 10, 6, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71}
# settings the emulator accepts without a model of their effect (payload, force-mode gains)
NO_EFFECT = {8, 17, 20, 21, 56, 57, 59, 65}
NAMES = {1: "movej", 2: "movej_ik", 3: "movel", 4: "movel_fk", 9: "speedj", 10: "speedl", 11: "servoj",
         15: "speed_stop", 16: "servo_stop", 18: "teach_mode", 19: "end_teach_mode", 24: "servol",
         29: "set_tcp", 30: "get_inverse_kin_args", 31: "protective_stop", 33: "stopl", 34: "stopj",
         35: "set_watchdog", 36: "is_pose_within_safety_limits", 37: "is_joints_within_safety_limits",
         39: "pose_trans", 40: "get_tcp_offset", 43: "get_forward_kinematics_default",
         44: "get_forward_kinematics_args", 46: "get_inverse_kin_default", 47: "is_steady",
         60: "get_inverse_kin_has_solution_default", 61: "get_inverse_kin_has_solution_args", 255: "stop_script"}
BANNER = re.compile(r'textmsg\("RTDE Control Script Loaded')


def is_control_script(text: str) -> bool:
    """ur-rtde's control script: its program name, banner and register protocol."""
    return (text.lstrip().startswith("def rtde_control():") and bool(BANNER.search(text))
            and "read_input_integer_reg(0)" in text)


def _offset(text: str, which: str) -> int:
    m = re.search(rf"# {which} register offset\s*(\d+)", text)
    return int(m.group(1)) if m else 0


class ControlScript:
    unknown_total = 0  # over all instances: what `ursim stats` reports after a reupload

    def __init__(self, text: str, controller):
        self.c = controller
        self.off_i, self.off_f = _offset(text, "int"), _offset(text, "float")
        self.started = False
        self.executing = False
        self.pending = None       # (cmd, done?) of a blocking command in progress
        self.async_done = None    # an async move or stop runs (move_thrd/stop_thrd): done?
        self.async_wr_count = self.async_op_id = 0
        self.unknown = collections.Counter()
        self.commands = collections.Counter()

    # ------------------------------------------------------------------ registers
    def in_i(self, i):
        return self.c.in_int[i + self.off_i]

    def in_f(self, i, n=1):
        v = self.c.in_double[i + self.off_f:i + self.off_f + n]
        return v[0] if n == 1 else np.array(v, float)

    def out_i(self, i, value):
        self.c.out_int[i + self.off_i] = int(value)

    def out_f6(self, i, values):
        for k, v in enumerate(values):
            self.c.out_double[i + self.off_f + k] = float(v)

    def _progress(self, value: int) -> None:
        """write_async_progress_register: change count, operation id, running bit, progress."""
        self.async_wr_count = (self.async_wr_count + 1) % 128
        if value == 0:
            self.async_op_id = (self.async_op_id + 1) % 128
        reg = self.async_wr_count * 65536 + self.async_op_id * 16777216
        if value >= 0:
            reg += min(value, 32767) + 32768
        self.out_i(2, reg)

    # ------------------------------------------------------------------ one pass of the loop
    def step(self, c) -> None:
        if not self.started:  # the script's preamble: reset_async_progress(); signal_ready()
            self.started = True
            self._progress(-1)
            self.out_i(0, 1)
        if self.async_done is not None and self.async_done():
            self.async_done = None
            self._progress(-1)
        if self.pending is not None:
            cmd, done = self.pending
            if not done():
                return
            self.pending = None
            self._answer_done(cmd)
            return
        cmd = self.in_i(0)
        if cmd in REALTIME:
            self.process(cmd)
            if c.program is self:
                self.out_i(0, 1)
        elif cmd == 0:
            self.executing = False
            self.out_i(0, 1)
        elif not self.executing:
            self.executing = True
            self.process(cmd)
            if self.pending is None:
                self._answer_done(cmd)

    def _answer_done(self, cmd: int) -> None:
        if cmd == 255:
            self.c.stop_program("stopScript")
        elif self.c.program is self:
            self.out_i(0, 2)

    def _block_until(self, cmd, done) -> None:
        self.pending = (cmd, done)

    def _fail(self, what: str) -> None:
        """A runtime error of the script (e.g. IK failed): the real program halts."""
        log.warning("control script: %s: the program halts", what)
        self.c.stop_program(what)

    # ------------------------------------------------------------------ process_cmd
    def process(self, cmd: int) -> None:
        c = self.c
        self.commands[NAMES.get(cmd, cmd)] += 1
        if cmd in (1, 2, 3, 4):
            self._move(cmd)
        elif cmd == 11:
            c.servo_j(self.in_f(0, 6), self.in_f(9), self.in_f(10))
        elif cmd == 24:
            if not c.servo_l(self.in_f(0, 6), self.in_f(9), self.in_f(10)):
                self._fail("servol: get_inverse_kin failed")
        elif cmd == 9:
            c.speed_j(self.in_f(0, 6), self.in_f(6))
        elif cmd in (15, 16):
            c.stop_motion(self.in_f(0))
            self._block_until(cmd, lambda: c.motion == "hold")
        elif cmd in (33, 34):
            self.async_done = None
            c.stop_motion(self.in_f(0))
            if self.in_i(1) == 1:  # async: the stop thread reports through the progress word
                self._progress(0)
                self.async_done = lambda: c.motion == "hold"
            else:
                self._block_until(cmd, lambda: c.motion == "hold")
        elif cmd in (18, 19):
            c.teach_mode(cmd == 18)
        elif cmd == 29:
            c.arm.set_tcp(self.in_f(0, 6))
        elif cmd == 31:
            c.protective_stop()
        elif cmd == 35:
            # rtde_set_watchdog("input_int_register_<offset>", min_frequency, "stop")
            c.set_watchdog(f"input_int_register_{self.off_i}", self.in_f(0), "stop")
        elif cmd in (36, 37):
            target = self.in_f(0, 6)
            ok = self._reachable(target) if cmd == 36 else bool(np.all(np.abs(target) <= K.JOINT_UPPER))
            self.out_i(1, int(ok))
        elif cmd == 40:
            self.out_f6(0, c.arm.tcp)
        elif cmd == 43:
            self.out_f6(0, c.arm.fk(c.plant.joints()))
        elif cmd == 44:
            from .kinematics import Arm
            self.out_f6(0, Arm(c.model, self.in_f(6, 6)).fk(self.in_f(0, 6)))
        elif cmd == 39:
            T = K.pose_to_matrix(self.in_f(0, 6)) @ K.pose_to_matrix(self.in_f(6, 6))
            self.out_f6(0, K.matrix_to_pose(T))
        elif cmd in (30, 46):
            near = self.in_f(6, 6) if cmd == 30 else c.plant.joints()
            q = c.arm.ik(self.in_f(0, 6), near)
            if q is None:
                self._fail("get_inverse_kin: no solution")
            else:
                self.out_f6(0, q)
        elif cmd in (60, 61):
            near = self.in_f(6, 6) if cmd == 61 else c.plant.joints()
            self.out_i(1, int(c.arm.ik(self.in_f(0, 6), near) is not None))
        elif cmd == 47:
            self.out_i(1, int(c.motion == "hold" and float(np.max(np.abs(c.plant.joint_speeds()))) < 1e-3))
        elif cmd == 255:
            log.info("control script: Received stop script!")
        elif cmd in NO_EFFECT:
            pass
        else:
            self.unknown[cmd] += 1
            ControlScript.unknown_total += 1
            log.warning("control script: command %d is not emulated; answered as the script would", cmd)

    def _reachable(self, pose) -> bool:
        c = self.c
        if np.linalg.norm(np.asarray(pose[:3])) > c.arm.reach():
            return False
        return c.arm.ik(pose, c.q_target) is not None

    def _move(self, cmd: int) -> None:
        c = self.c
        target, v, a, is_async = self.in_f(0, 6), self.in_f(6), self.in_f(7), self.in_i(1) == 1
        self.async_done = None  # stop_async_move(): a new move replaces a running one
        if cmd == 2:
            q = c.arm.ik(target, c.q_target)
            if q is None:
                return self._fail("movej_ik: get_inverse_kin failed")
            ok = c.move_j(q, v, a)
        elif cmd == 1:
            ok = c.move_j(target, v, a)
        else:
            pose = c.arm.fk(target) if cmd == 4 else target
            ok = c.move_l(pose, v, a)
        if not ok:
            return self._fail(f"{NAMES[cmd]}: the pose is out of reach")
        if is_async:
            self._progress(0)
            self.async_done = lambda: not c.moving
        else:
            self._block_until(cmd, lambda: not c.moving)
