"""The twin as the UR emulator's plant (cbl.ursim.twin_plant): its drives lag, its arm
touches the scene, its scene resets. Its pictures: tests/bridge/test_camera.py."""
from __future__ import annotations

import numpy as np
import pytest

from cbl_core.errors import CBLError

pytestmark = pytest.mark.slow  # the twin's simulator: not in make test-fast

TASK = "CBL-CubePushDifficult-v0"


@pytest.fixture(scope="module")
def plant():
    from cbl.ursim.twin_plant import TwinPlant

    p = TwinPlant(TASK, "table2", frequency=125)
    yield p
    p.close()


def test_the_plant_runs_at_the_servo_rate(plant):
    u = plant.world.u
    assert (u.control_freq, u.sim_freq) == (125, 500)
    assert plant.period == pytest.approx(0.008)
    from cbl.ursim.twin_plant import TwinPlant

    for bad in ({"frequency": 123.5}, {"frequency": 0}, {"discrepancy": "huge"}):
        with pytest.raises(CBLError):
            TwinPlant(TASK, **bad)


def test_a_joint_target_is_followed_with_a_lag(plant):
    plant.reset_scene(1)
    q0 = plant.joints()
    target = q0 + np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.0])
    plant.step(target)
    moved = plant.joints() - q0
    assert 0.0 < moved[0] < 0.05  # one period: on its way, far from there
    assert plant.joint_speeds()[0] > 0.1
    for _ in range(74):  # 0.6 s
        plant.step(target)
    np.testing.assert_allclose(plant.joints(), target, atol=3e-3)
    assert abs(plant.joint_speeds()[0]) < 0.1
    assert plant.scene_status()["time"] == pytest.approx(75 * 0.008)
    with pytest.raises(CBLError, match="6 finite"):
        plant.step([0.0, np.nan, 0, 0, 0, 0])


def test_the_arm_driven_into_the_table_is_in_contact_and_a_reset_clears_it(plant):
    plant.reset_scene(1)
    q0 = plant.joints()
    down = np.array([0.0, 0.5, 0.5, 0.0, 0.0, 0.0])  # shoulder and elbow down: the tool into the table
    contact = False
    for i in range(250):
        plant.step(q0 + down * min(1.0, i / 100))
        if plant.arm_contact():
            contact = True
            break
    assert contact
    assert plant.scene_status()["collision"] is True
    ic = plant.reset_scene(4)
    assert {"cube_xy", "goal_xy", "robot_base", "robot_qpos"} <= set(ic)
    import json
    json.dumps(ic)
    status = plant.scene_status()
    assert status == {"success": False, "collision": False, "ic_seed": 4, "time": 0.0}
    assert not plant.arm_contact()
    np.testing.assert_allclose(plant.joints(), ic["robot_qpos"], atol=1e-4)
