"""The SAPIEN objects behind ManiSkill's batched structs: the one module that reads them.

ManiSkill 3 (3.0.1) keeps, in each struct, one SAPIEN object per sub-scene in dataclass
fields it names `_objs` (entities, articulation joints) and `_bodies` (PhysX components),
and gives no other accessor; its own tasks and scene code read those fields
(mani_skill/envs/scene.py, tasks/tabletop/pick_single_ycb.py). Contact filtering, joint
velocity limits and the twin's mass and friction need them.
"""
from __future__ import annotations


def entities(struct) -> list:
    """The SAPIEN entities of an Actor or Link, or the PhysX joints of an ArticulationJoint."""
    return list(struct._objs)


def physx_bodies(struct) -> list:
    """The PhysX rigid-body components of an Actor or Link, one per sub-scene."""
    return list(struct._bodies)
