"""What the UR controller reports about itself, read every servo cycle, and what the bridge
makes of it: move, hold (wait for it to clear) or abort.

The codes are those of UR's RTDE guide, as ur-rtde's `getRuntimeState`,
`getSafetyStatusBits`, `getRobotStatus` and `getSafetyMode`/`getRobotMode` return them. A
verdict never says "move" unless every one of them says so: a state the bridge does not
know is a hold.
"""
from __future__ import annotations

import dataclasses

# runtime_state (the program's state)
RUNTIME_STOPPING, RUNTIME_STOPPED, RUNTIME_PLAYING, RUNTIME_PAUSING, RUNTIME_PAUSED, RUNTIME_RESUMING = range(6)
RUNTIME_NAMES = {0: "stopping", 1: "stopped", 2: "playing", 3: "pausing", 4: "paused", 5: "resuming"}

# safety_status_bits
SAFETY_BITS = {0: "normal mode", 1: "reduced mode", 2: "protective stop", 3: "recovery mode",
               4: "safeguard stop", 5: "system emergency stop", 6: "robot emergency stop",
               7: "emergency stop", 8: "violation", 9: "fault", 10: "stopped due to safety"}
BIT_NORMAL, BIT_REDUCED, BIT_PROTECTIVE, BIT_RECOVERY, BIT_SAFEGUARD = 0, 1, 2, 3, 4
EMERGENCY_BITS = (5, 6, 7)
FAULT_BITS = (8, 9)

# robot_status_bits
ROBOT_BIT_POWER_ON, ROBOT_BIT_PROGRAM_RUNNING = 0, 1

# robot_mode: 7 is RUNNING (powered, brakes released, ready to move)
ROBOT_MODE_RUNNING = 7
# safety_mode: 1 is NORMAL
SAFETY_MODE_NORMAL = 1


def _bit(value: int, bit: int) -> bool:
    return bool((int(value) >> bit) & 1)


class OutputAge:
    """How old the controller's newest package is, from the controller's own timestamps.

    Counting from when the servo loop first *saw* a new timestamp would add the loop's
    phase against the controller's: a package that came 1 ms after one read is seen a
    period later, so one package a little late would read as two periods of silence. Here
    the offset between the two clocks is the smallest (now - timestamp) seen, which is the
    fastest delivery; a package's age is how much later than that it is now. The offset may
    creep up by DRIFT s per s, so two clocks that drift apart are followed; a timestamp
    that goes back (the controller restarted) starts over."""

    DRIFT = 1e-4  # s/s: far above two quartz clocks' drift (tens of ppm)

    def __init__(self):
        self._ts = self._offset = self._t = None

    def update(self, now: float, timestamp: float) -> float:
        """The age (s) of the newest package at `now` (the bridge's monotonic clock)."""
        ts = float(timestamp)
        if self._ts is None or ts < self._ts:
            self._ts, self._offset, self._t = ts, now - ts, now
            return 0.0
        self._offset += self.DRIFT * max(0.0, now - self._t)
        self._t = now
        if ts != self._ts:
            self._ts = ts
            self._offset = min(self._offset, now - ts)
        return max(0.0, now - ts - self._offset)


@dataclasses.dataclass(frozen=True)
class ControllerState:
    """One cycle's reading. `stale_s`: the age (s) of the controller's newest output
    package beyond the fastest delivery seen (`OutputAge`); more than two periods means
    its output stopped."""
    runtime_state: int
    safety_bits: int
    robot_bits: int
    timestamp: float
    stale_s: float = 0.0

    @property
    def program_running(self) -> bool:
        return _bit(self.robot_bits, ROBOT_BIT_PROGRAM_RUNNING)

    @property
    def protective_stop(self) -> bool:
        return _bit(self.safety_bits, BIT_PROTECTIVE)

    @property
    def emergency_stop(self) -> bool:
        return any(_bit(self.safety_bits, b) for b in EMERGENCY_BITS)

    def safety_flags(self) -> list:
        """The safety status bits that are set, by name (normal mode left out)."""
        return [name for bit, name in SAFETY_BITS.items() if bit != BIT_NORMAL and _bit(self.safety_bits, bit)]


@dataclasses.dataclass(frozen=True)
class Verdict:
    kind: str          # "move", "hold" or "abort"
    reason: str | None = None
    code: str | None = None  # which state decided: "estop", "fault", "stale", "protective", ...


MOVE = Verdict("move")


def assess(state: ControllerState, period: float) -> Verdict:
    """What the bridge may do this cycle. Abort: an emergency stop, a fault or a violation
    (a person must look at the robot). Hold: output stale for over two periods, a protective
    or safeguard stop, reduced or recovery mode (the controller then scales speed down and
    the executed timing no longer follows the skill's), a program not playing, or safety
    status bits without "normal mode"."""
    if state.emergency_stop:
        return Verdict("abort", "emergency stop (safety status: " + ", ".join(state.safety_flags()) + ")", "estop")
    if any(_bit(state.safety_bits, b) for b in FAULT_BITS):
        return Verdict("abort", "safety fault (safety status: " + ", ".join(state.safety_flags()) + ")", "fault")
    if state.stale_s > 2.0 * period:
        return Verdict("hold", f"controller output stale for {1000 * state.stale_s:.0f} ms "
                               f"(> 2 periods of {1000 * period:.0f} ms)", "stale")
    if state.protective_stop:
        return Verdict("hold", "protective stop", "protective")
    if _bit(state.safety_bits, BIT_SAFEGUARD):
        return Verdict("hold", "safeguard stop", "safeguard")
    for bit in (BIT_REDUCED, BIT_RECOVERY):
        if _bit(state.safety_bits, bit):
            return Verdict("hold", SAFETY_BITS[bit], SAFETY_BITS[bit].split()[0])
    if not _bit(state.safety_bits, BIT_NORMAL):
        return Verdict("hold", f"safety status {state.safety_bits:#x} is not normal mode", "not_normal")
    if state.runtime_state != RUNTIME_PLAYING or not state.program_running:
        name = RUNTIME_NAMES.get(state.runtime_state, f"state {state.runtime_state}")
        return Verdict("hold", f"the control script is not playing (program {name})", "not_playing")
    return MOVE
