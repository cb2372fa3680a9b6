"""What the emulated controller moves: the plant behind `cbl ursim`.

The controller (cbl.ursim.controller) computes, once per servo period, the joint target
its servo loop would send to the joint drives; a plant turns that into the joints the
encoders read back. `KinematicPlant` follows the target exactly (a robot without
dynamics, for tests of the protocol); `cbl.ursim.twin_plant.TwinPlant` runs the task's
twin scene, whose drives lag and whose arm can touch the scene (a protective stop).
"""
from __future__ import annotations

import abc

import numpy as np


class Plant(abc.ABC):
    """One servo period at a time. The controller calls `step` from its real-time loop,
    every `period` seconds of wall-clock time, and nothing else moves the joints."""

    period: float = 0.008  # s; set by the controller before the first step

    @abc.abstractmethod
    def joints(self) -> np.ndarray:
        """The actual joint positions (6,), rad."""

    @abc.abstractmethod
    def joint_speeds(self) -> np.ndarray:
        """The actual joint speeds (6,), rad/s."""

    @abc.abstractmethod
    def step(self, q_target: np.ndarray) -> None:
        """Advance one period with the drives aimed at q_target (6,)."""

    def arm_contact(self) -> bool:
        """True while a link of the arm touches something: the controller's protective stop."""
        return False

    # The scene behind the robot, where the plant has one (the twin's). On a real cell a
    # person puts the scene back between episodes; the emulator's dashboard extension
    # `ursim reset SEED` does it through these, and `ursim scene` reads the outcome.
    def reset_scene(self, ic_seed: int) -> dict:
        """Put the scene at the IC of `ic_seed` and the arm at the task's start joints
        (a person jogging it home); returns the IC as made. A plant without a scene raises."""
        raise NotImplementedError("this plant has no scene")

    def scene_status(self) -> dict:
        """{"success", "collision", ...} of the scene as it is now; {} without a scene."""
        return {}

    def close(self) -> None:
        pass


class KinematicPlant(Plant):
    """The joints are where the drives are aimed, at once: the controller's own servo
    dynamics (lookahead and gain) are then the only lag."""

    def __init__(self, q0):
        self._q = np.asarray(q0, float).reshape(6).copy()
        self._qd = np.zeros(6)

    def joints(self) -> np.ndarray:
        return self._q.copy()

    def joint_speeds(self) -> np.ndarray:
        return self._qd.copy()

    def step(self, q_target: np.ndarray) -> None:
        q = np.asarray(q_target, float).reshape(6)
        self._qd = (q - self._q) / self.period
        self._q = q.copy()
