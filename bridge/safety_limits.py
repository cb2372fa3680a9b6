"""The bridge's safety limits.

`SafetyLimits`: the workspace box, speed and acceleration limits, joint limits, marker age,
the hand-eye agreement and protective stops per window, validated from a dict; a value that loosens a default
must be named as an explicit override (`bridge.safety.SafetyMonitor` logs each one).
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import numpy as np

from cbl_core import ur5_kinematics as kin
from cbl_core.errors import CBLError

# The workspace box (tool0 position, base frame, m). The UR5 stands on the table at the
# origin and works in front of it (+x). Both tasks' HAP task spaces (actors/hap_spaces.py:
# push x 0.28..0.64, y -0.04..0.20, z 0.12..0.48; drawer x 0.24..0.60, y -0.16..0.16,
# z 0.24..0.52) fit inside with one HAP grid step (4 cm) to spare on every side; x >= 0.20
# keeps the tool off the base and shoulder column, and the far top corner stays inside the
# 0.85 m reach. A box cannot see the tool's orientation: the 13 cm pusher pointing down at
# z = 0.08 is in the table, which the HAP envelope's tool clearance catches.
WORKSPACE_MIN = (0.20, -0.20, 0.08)
WORKSPACE_MAX = (0.68, 0.24, 0.56)
# ur-rtde's moveL defaults (speed 0.25 m/s, acceleration 1.2 m/s^2); 0.25 m/s is also the
# servo loop's speed (diffusion_policy's max_pos_speed) and 0.6 rad/s its rotation limit.
MAX_SPEED = 0.25
MAX_ACCELERATION = 1.2
MAX_ANGULAR_SPEED = 0.6
# At 0.25 m/s the tool moves 5 cm in 0.2 s, about the pusher paddle's width: older marker
# poses are no longer the scene. A 30 fps camera delivers six frames in that time.
MARKER_MAX_AGE = 0.2
# Perception against the robot's own reading: the tool marker, at rest, must put the flange
# within this of where the joints put it (the twin's perception errs by about 5 mm there;
# docs/results.md). More is a camera-to-base calibration, or a marker, that has moved.
MAX_HAND_EYE_ERROR = 0.03
# SenseAct's rule: more stops than this within the window is the setup failing, not bad luck.
MAX_PROTECTIVE_STOPS = 3
PROTECTIVE_STOP_WINDOW = 60.0  # s
REL_SLACK = 1e-9  # floating-point slack on every "at most" comparison


# How a value loosens its default: "<" a smaller one (on any axis), ">" a larger one. The
# joint limits and joint speed may never pass the UR5's own, whatever the overrides.
_LOOSER = {"workspace_min": "<", "workspace_max": ">", "max_speed": ">", "max_angular_speed": ">",
           "max_acceleration": ">", "max_joint_speed": ">", "joint_lower": "<", "joint_upper": ">",
           "marker_max_age": ">", "max_hand_eye_error": ">", "max_protective_stops": ">", "protective_stop_window": "<"}
_HARDWARE = {"joint_lower": tuple(kin.JOINT_LOWER), "joint_upper": tuple(kin.JOINT_UPPER),
             "max_joint_speed": float(np.min(kin.JOINT_VELOCITY_LIMIT))}
_VECTORS = {"workspace_min": 3, "workspace_max": 3, "joint_lower": 6, "joint_upper": 6}


def _loosens(name: str, value, than) -> bool:
    v, d = np.ravel(value), np.ravel(than)
    return bool(np.any(v < d if _LOOSER[name] == "<" else v > d))


@dataclasses.dataclass(frozen=True)
class SafetyLimits:
    workspace_min: tuple = WORKSPACE_MIN           # m, tool0 x, y, z in the base frame
    workspace_max: tuple = WORKSPACE_MAX
    max_speed: float = MAX_SPEED                   # m/s, tool0
    max_angular_speed: float = MAX_ANGULAR_SPEED   # rad/s
    max_acceleration: float = MAX_ACCELERATION     # m/s^2
    max_joint_speed: float = _HARDWARE["max_joint_speed"]  # rad/s, the UR5's 180 deg/s
    joint_lower: tuple = _HARDWARE["joint_lower"]  # rad
    joint_upper: tuple = _HARDWARE["joint_upper"]
    marker_max_age: float = MARKER_MAX_AGE         # s
    max_hand_eye_error: float = MAX_HAND_EYE_ERROR  # m, tool marker against the joints, at rest
    max_protective_stops: int = MAX_PROTECTIVE_STOPS
    protective_stop_window: float = PROTECTIVE_STOP_WINDOW  # s
    overrides: tuple = ()                          # the names allowed to loosen a default

    def __post_init__(self):
        for name in _LOOSER:
            raw, n = getattr(self, name), _VECTORS.get(name)
            try:
                v = tuple(float(x) for x in raw) if n else float(raw)
            except (TypeError, ValueError):
                v = () if n else math.nan
            if n and (len(v) != n or not all(map(math.isfinite, v))):
                raise CBLError(f"safety limit {name} must be {n} finite numbers, got {raw!r}")
            if name == "max_protective_stops":
                if isinstance(raw, bool) or not isinstance(raw, (int, np.integer)) or raw < 0:
                    raise CBLError(f"safety limit {name} must be a whole number >= 0, got {raw!r}")
                v = int(raw)
            elif not n and not (math.isfinite(v) and v > 0):
                raise CBLError(f"safety limit {name} must be a positive number, got {raw!r}")
            object.__setattr__(self, name, v)
        for lo, hi in (("workspace_min", "workspace_max"), ("joint_lower", "joint_upper")):
            if not all(a < b for a, b in zip(getattr(self, lo), getattr(self, hi))):
                raise CBLError(f"safety limits {lo} {list(getattr(self, lo))} must be below "
                               f"{hi} {list(getattr(self, hi))} on every axis")
        overrides = (self.overrides,) if isinstance(self.overrides, str) else tuple(self.overrides)
        for name in overrides:
            if name not in _LOOSER:
                raise CBLError(f"unknown safety override {name!r}; known: {', '.join(_LOOSER)}")
        object.__setattr__(self, "overrides", overrides)
        for name, hard in _HARDWARE.items():
            if _loosens(name, getattr(self, name), hard):
                raise CBLError(f"safety limit {name} {getattr(self, name)} goes past the UR5's own {hard}")
        for name in _LOOSER:
            if _loosens(name, getattr(self, name), _DEFAULTS[name]) and name not in overrides:
                raise CBLError(f"safety limit {name} = {getattr(self, name)} loosens the default "
                               f"{_DEFAULTS[name]}; pass it as an explicit override to allow that")

    @property
    def loosened(self) -> list:
        """'name: default -> value' for every limit an override loosened."""
        return [f"{n}: {_DEFAULTS[n]} -> {getattr(self, n)}" for n in _LOOSER
                if _loosens(n, getattr(self, n), _DEFAULTS[n])]

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, config=None, overrides=None) -> "SafetyLimits":
        """Limits from a config mapping (which may only tighten the defaults) and an
        explicit `overrides` mapping (which may loosen them; the monitor logs each)."""
        for what, d in (("limits", config), ("overrides", overrides)):
            if d is not None and not isinstance(d, Mapping):
                raise CBLError(f"safety {what} must be a mapping of name: value, got {type(d).__name__}")
        config, overrides = dict(config or {}), dict(overrides or {})
        for k in [*config, *overrides]:
            if k not in _LOOSER:
                raise CBLError(f"unknown safety limit {k!r}; known: {', '.join(_LOOSER)}")
        return cls(**{**config, **overrides}, overrides=tuple(overrides))


_DEFAULTS = {f.name: f.default for f in dataclasses.fields(SafetyLimits)}
