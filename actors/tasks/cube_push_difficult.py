"""CBL-CubePushDifficult-v0: the cube push with the cube spawning close to the wall.

Same scene, success and target as `CBL-CubePushSimple-v0`, but the gap between the wall
and the cube's side is 1.0..2.5 cm: the wrist (radius 4 cm) of a vertical tool would
strike the wall, so the end effector must tilt away from the wall (roll about the push
direction) to reach behind the cube, leaving far fewer valid poses.
"""
from __future__ import annotations

from mani_skill.utils.registration import register_env

from .cube_push_simple import CubePushSimpleEnv


@register_env("CBL-CubePushDifficult-v0", max_episode_steps=150)
class CubePushDifficultEnv(CubePushSimpleEnv):
    gap_range = (0.01, 0.025)
