"""`cbl hap probe`: the designer's estimate of checks 2 and 3 for an obstacle added to a
task's scene (actors/scene_probe.py)."""
import json

import numpy as np
import pytest

from actors.scene_probe import parse_box, start_qpos
from cbl_core.errors import CBLError
from cbl_core.ur5_collision import UR5CollisionModel
from hap_helpers import TASK
from helpers import assert_one_line_error, run_main


def test_a_box_is_six_numbers_with_positive_half_sizes():
    b = parse_box("0.5,0,0.3,0.1,0.2,0.05", "x")
    assert b.centre == (0.5, 0.0, 0.3) and b.half == (0.1, 0.2, 0.05)
    for bad in ("0.5,0,0.3", "a,b,c,d,e,f", "0,0,0,0.1,0,0.1", "0,0,nan,0.1,0.1,0.1"):
        with pytest.raises(CBLError, match="cx,cy,cz,hx,hy,hz"):
            parse_box(bad, "x")


def _probe(*extra):
    rc, out, err = run_main("hap", "probe", "--task", TASK, "--episodes", "12", "--seed", "2", *extra, "--json")
    assert rc == 0, err
    return json.loads(out)


@pytest.mark.slow  # the task's demonstrations
def test_a_box_at_the_elbow_stops_every_episode_and_a_far_one_changes_nothing():
    plain = _probe()
    far = _probe("--add-box=-3,0,0,0.1,0.1,0.1")  # "=": a value starting with "-"
    for k in ("batches", "admitted_batches", "tracked_arm_collides", "tracked_jumps"):
        assert far[k] == plain[k], k
    assert far["demo_clearance"]["added_0"] > 2.0
    # A box around the elbow of the start posture: the first batch of every episode runs
    # into it, so each episode has one batch, and every admitted one collides with the arm.
    elbow = UR5CollisionModel().link_frames(start_qpos(TASK)[None])[0, 3, :3, 3]
    at = _probe("--add-box=" + ",".join(f"{v:.4f}" for v in elbow) + ",0.05,0.05,0.05")
    assert at["batches"] == 12
    assert at["gmm_clearance"]["added_0"] < 0 and at["demo_clearance"]["added_0"] < 0
    assert at["tracked_arm_collides"] == at["admitted_batches"]
    assert at["bad_fraction_of_admitted"] in (1.0, None)
    assert 0.0 <= plain["bad_fraction_of_all"] <= 1.0 and plain["batches"] >= 12


def test_hap_probe_bad_input():
    for args, words in ((("--task", "CBL-Nope-v0"), "unknown task"),
                        (("--task", TASK, "--add-box", "1,2"), "cx,cy,cz"),
                        (("--task", TASK, "--episodes", "0"), "episodes")):
        rc, _, err = run_main("hap", "probe", *args)
        assert_one_line_error(rc, err)
        assert words in err, err
    assert np.all(np.isfinite(start_qpos(TASK)))
