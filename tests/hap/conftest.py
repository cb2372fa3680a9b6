"""Fixtures of the HAP tests: a coarse roadmap (8 cm grid, four tool rolls) built once per
module, its pose set, graph and file, and two recorded demonstrations."""
import pytest

import hap.subspaces
from cbl_core.ur5_collision import UR5CollisionModel
from hap.build import build_roadmap
from hap.graph import task_space_graph
from hap.pose_set import build_pose_set
from hap_helpers import PARAMS, TASK, coarse_space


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
