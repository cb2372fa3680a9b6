"""Shared fixtures and helpers of the HAP tests: a coarse roadmap built once per module."""
import dataclasses
import json
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest

import hap.subspaces
from cbl_core import ur5_kinematics as kin
from cbl_core.errors import CBLError
from cbl_core.ur5_collision import UR5CollisionModel
from cbl_core.ur5_model import PUSHER_LENGTH, PUSHER_RADIUS
from hap.build import HAPParams, build_roadmap, default_cache_dir, fingerprint, load_or_build
from hap.graph import WRIST_RADIUS, joint_delta, task_space_graph
from hap.metric import ORIENTATION_WEIGHT, pose_embedding, pose_metric
from hap.pose_set import build_pose_set
from hap.roadmap import REQUIRED, Roadmap
from helpers import assert_one_line_error, run_cli  # noqa: F401  (re-exported to the HAP tests)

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


@pytest.fixture(scope="module")
def space():
    return coarse_space()


@pytest.fixture(scope="module")
def model():
    return UR5CollisionModel()


@pytest.fixture(scope="module")
def built(space):
    """The coarse roadmap, with every growth the decomposition tried (spied on grow)."""
    growths = []
    real_grow = hap.subspaces.grow

    def spy(checker, available, root, root_solution, c_max):
        g = real_grow(checker, available, root, root_solution, c_max)
        growths.append({"checker": checker, "available": available.copy(), "c_max": c_max, "g": g})
        return g

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(hap.subspaces, "grow", spy)
        rm = build_roadmap(space, PARAMS)
    return rm, growths


@pytest.fixture(scope="module")
def rm(built):
    return built[0]


@pytest.fixture(scope="module")
def growths(built):
    return built[1]


@pytest.fixture(scope="module")
def pose_set(space, model):
    return build_pose_set(space, model)


@pytest.fixture(scope="module")
def graph(rm, pose_set, space):
    return task_space_graph(pose_set, rm.meta["params"]["radius"], space.obstacles)


@pytest.fixture(scope="module")
def rm_file(rm, tmp_path_factory):
    path = tmp_path_factory.mktemp("roadmap") / "push.npz"
    rm.save(path)
    return path


@pytest.fixture(scope="module")
def demos_dir(tmp_path_factory):
    from actors.demo_recording import record_demos
    out = tmp_path_factory.mktemp("demos") / TASK
    record_demos(TASK, num=2, seed=0, out_dir=out, progress=False)
    return out


def fk_matches(q, poses):
    dp, dr = kin.pose_distance(kin.fk(q), poses)
    return (dp <= 1e-6) & (dr <= 1e-6)


