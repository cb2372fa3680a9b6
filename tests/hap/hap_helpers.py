"""Constants and helpers of the HAP tests (their fixtures are in conftest.py)."""
import dataclasses

from cbl_core import ur5_kinematics as kin
from hap.build import HAPParams

TASK = "CBL-CubePushDifficult-v0"
OTHER_TASK = "CBL-CubePushSimple-v0"
ROLLS = (0, 1, 9, 10)  # indices into PUSH_ROLLS_DEG: +50, +40, -40, -50 degrees
PARAMS = HAPParams(roots=2, max_subspaces=3)
ARRAYS = ("poses", "q", "subspace", "edges", "ik_q", "ik_valid")
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def coarse_space(resolution=0.08, rolls=ROLLS):
    from actors.hap_spaces import task_space
    s = task_space(TASK)
    return dataclasses.replace(s, resolution=resolution,
                               orientations=[s.orientations[i] for i in rolls])


def fk_matches(q, poses):
    dp, dr = kin.pose_distance(kin.fk(q), poses)
    return (dp <= 1e-6) & (dr <= 1e-6)
