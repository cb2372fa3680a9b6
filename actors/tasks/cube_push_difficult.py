"""CBL-CubePushDifficult-v0: the cube push with the cube spawning close to the wall.

Same scene, success and target as `CBL-CubePushSimple-v0`, but the gap between the wall
and the cube's side is 0.8..1.8 cm. A vertical tool's wrist (radius 4 cm) would strike
the wall (measured: without tilt the demonstrator collides below a 1.85 cm gap), so the
end effector must tilt away from the wall (roll about the push direction) to reach
behind the cube, leaving far fewer valid poses.
"""
from __future__ import annotations

from mani_skill.utils.registration import register_env

from .cube_push_simple import CubePushSimpleEnv


@register_env("CBL-CubePushDifficult-v0", max_episode_steps=150)
class CubePushDifficultEnv(CubePushSimpleEnv):
    gap_range = (0.008, 0.018)
