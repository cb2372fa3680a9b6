"""The constraint's tool check, the audit's scores on crafted batches, and `cbl hap audit`
end to end on a coarse roadmap."""
import json

import numpy as np
import pytest

from cbl.experiments.hap_audit import BatchRecord, arm_collisions, disagree_with_baseline, score, tracked_bad
from actors.demonstrator import R_DOWN
from cbl_core import ur5_kinematics as kin
from cbl_core.errors import CBLError
from cbl_core.ur5_collision import TOOL_RADII, Box, tool_clear, tool_clearance
from cbl_core.ur5_model import PADDLE_RADIUS, PUSHER_LENGTH
from hap.roadmap import PoseConstraint
from hap_helpers import OTHER_TASK, TASK
from helpers import assert_one_line_error, run_main

DOWN = kin.matrix_to_axis_angle(R_DOWN)
TABLE = Box("table", (0.0, 0.0, -0.05), (2.0, 2.0, 0.05))  # top face at z = 0


def _down(x, y, z):
    return np.concatenate([[x, y, z], DOWN])


# ----------------------------------------------------------------------------- tool check
def test_tool_clearance_is_the_paddle_height_over_the_table():
    # Tool down: the paddle's axis sits PUSHER_LENGTH below tool0, its surface a radius lower.
    for gap in (0.02, 0.006, 0.0, -0.004):
        z = PUSHER_LENGTH + PADDLE_RADIUS + gap
        c = tool_clearance(_down(0.4, 0.1, z)[None], [TABLE])[0]
        assert c == pytest.approx(gap, abs=1e-9)
        assert tool_clear(_down(0.4, 0.1, z)[None], [TABLE], 0.0)[0] == (gap >= 0)
        assert tool_clear(_down(0.4, 0.1, z)[None], [TABLE], 0.005)[0] == (gap >= 0.005)
    assert np.isinf(tool_clearance(_down(0.4, 0.1, 0.3)[None], [])[0])
    assert TOOL_RADII.max() == PADDLE_RADIUS


def test_tool_clearance_sees_a_turned_box():
    # A wall 2 cm thick turned 30 degrees about z, the tool 1 cm from its face.
    a = np.deg2rad(30)
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    normal = rot[:, 1]
    wall = Box("wall", tuple(0.5 * normal + np.array([0, 0, 0.2])), (0.3, 0.01, 0.2), rot)
    tip = 0.5 * normal - (0.01 + 0.01 + PADDLE_RADIUS + 0.012) * normal  # beyond the paddle's half width
    pose = _down(tip[0], tip[1], PUSHER_LENGTH + 0.2)
    c = tool_clearance(pose[None], [wall])[0]
    assert 0.0 < c < 0.02
    inside = _down(*(0.5 * normal)[:2], PUSHER_LENGTH + 0.2)
    assert tool_clearance(inside[None], [wall])[0] < -0.01


def test_constraint_flags_a_pose_into_the_table_that_membership_passes():
    over = _down(0.4, 0.1, PUSHER_LENGTH + PADDLE_RADIUS + 0.006)  # 6 mm above, as the pushes go
    into = over - np.array([0, 0, 0.02, 0, 0, 0])  # 14 mm inside, 2 cm from the allowed pose
    c = PoseConstraint(over[None], 0.04, "test", obstacles=[TABLE])
    assert c.member(into[None])[0] and not c.passes(into[None])[0]
    assert c(over[None]) is True and c(np.stack([over, into])) is False
    loose = PoseConstraint(over[None], 0.04, "test", obstacles=[TABLE], tool_margin=None)
    assert loose(into[None]) is True  # the paper's query alone lets it through
    # Obstacles of the IC replace the last IC's, the static ones stay.
    block = Box("cabinet", (0.42, 0.1, 0.08), (0.01, 0.05, 0.02))  # against the rod's side
    c.set_ic_obstacles([block])
    assert c(over[None]) is False and len(c.obstacles) == 2
    c.set_ic_obstacles([])
    assert c(over[None]) is True


def test_the_branch_check_refuses_a_pose_tracked_in_another_ik_branch():
    pose = _down(0.45, 0.05, 0.25)
    res = kin.ik(pose)
    mine, flipped = res.q[0], res.q[1]  # the same pose, the wrist in its other branch
    assert res.valid[0] and res.valid[1] and np.abs(kin.wrap_angle(mine - flipped)).max() > 1.0
    c = PoseConstraint(pose[None], 0.04, "test", tool_margin=None, configurations=mine[None], branch_tolerance=1.0)
    near = pose + np.array([0.01, 0, 0, 0, 0, 0])
    q_near = kin.nearest_ik(near, mine)[0]  # a centimetre on, tracked from the roadmap's configuration
    assert c.follows_branch
    assert c.passes(near[None], q=q_near[None])[0]
    assert not c.passes(pose[None], q=flipped[None])[0]
    assert not c.passes(pose[None], q=(mine + 2 * np.pi * np.eye(6)[0] + 1.2 * np.eye(6)[3])[None])[0]
    assert c.passes(pose[None], q=(mine + 2 * np.pi * np.eye(6)[0])[None])[0]  # 2 pi apart is the same joint angle
    assert c.passes(pose[None])[0]  # without joint targets, membership alone
    plain = PoseConstraint(pose[None], 0.04, "test", tool_margin=None)
    assert not plain.follows_branch and plain.passes(pose[None], q=flipped[None])[0]
    with pytest.raises(CBLError, match="joint targets"):
        c.passes(np.stack([pose, pose]), q=mine[None])
    with pytest.raises(CBLError, match="configuration per allowed pose"):
        PoseConstraint(pose[None], 0.04, "test", configurations=np.stack([mine, mine]), branch_tolerance=1.0)


def test_the_tool_is_checked_where_the_arm_will_be():
    # The arm lags the command and cuts its corners: the tool is checked at the reached
    # pose, membership at the commanded one.
    over = _down(0.4, 0.1, PUSHER_LENGTH + PADDLE_RADIUS + 0.006)
    dipped = over - np.array([0, 0, 0.008, 0, 0, 0])  # 2 mm inside the table
    c = PoseConstraint(over[None], 0.04, "test", obstacles=[TABLE])
    assert not c.passes(over[None], reached=dipped[None])[0]  # commanded clear, reached inside
    assert c.passes(dipped[None], reached=over[None])[0]  # commanded inside, the arm stays clear
    far = over + np.array([0.2, 0, 0, 0, 0, 0])  # no member: refused wherever the arm is
    assert not c.passes(far[None], reached=over[None])[0]
    # Half a millimetre of margin by default, none when asked.
    grazing = over - np.array([0, 0, 0.0058, 0, 0, 0])  # 0.2 mm clear
    assert not c.passes(grazing[None])[0]
    assert PoseConstraint(over[None], 0.04, "test", obstacles=[TABLE], tool_margin=0.0).passes(grazing[None])[0]
    with pytest.raises(CBLError, match="reached poses"):
        c.passes(np.stack([over, over]), reached=over[None])


# ----------------------------------------------------------------------------- scores
def _batch(outcome, flags, collides=False, jump=0.1, whole=None):
    return BatchRecord("uniform", 0, 0, outcome, flags, whole or flags, 40, 0.01, 0.01, collides, collides, jump)


def test_scores_on_crafted_batches():
    batches = (
        [_batch("collision", {"a": True, "b": True})] * 3 + [_batch("collision", {"a": False, "b": True})]
        + [_batch("success", {"a": False, "b": True})] * 2 + [_batch("success", {"a": False, "b": False})] * 6
        + [_batch("neither", {"a": True, "b": True})] * 5)
    a, b = score(batches, "a"), score(batches, "b")
    assert a == {"recall": 0.75, "false_alarm": 0.0, "colliding_batches": 4, "successful_batches": 8}
    assert b["recall"] == 1.0 and b["false_alarm"] == 0.25
    # The whole batch's verdict, also on poses that never ran, is scored apart.
    late = [_batch("success", {"a": False}, whole={"a": True}), _batch("success", {"a": False}, whole={"a": False})]
    assert score(late, "a")["false_alarm"] == 0.0 and score(late, "a", whole_batch=True)["false_alarm"] == 0.5
    # Nothing to score gives None, not a number.
    assert score([_batch("neither", {"a": True})], "a") == {
        "recall": None, "false_alarm": None, "colliding_batches": 0, "successful_batches": 0}


def test_arm_collisions_and_disagreement_count_only_what_they_say():
    batches = [_batch("neither", {"hap": False, "baseline": False}, collides=True),
               _batch("neither", {"hap": True, "baseline": False}, collides=True),
               _batch("success", {"hap": False, "baseline": False}),
               _batch("collision", {"hap": True, "baseline": True}, collides=True)]
    arm = arm_collisions(batches, "baseline")
    assert arm == {"admitted_batches": 3, "batches": 2, "fraction": 2 / 3}
    assert arm_collisions(batches, "hap") == {"admitted_batches": 2, "batches": 1, "fraction": 0.5}
    assert disagree_with_baseline(batches, "hap", "baseline") == 0.25
    assert disagree_with_baseline(batches, "baseline", "baseline") == 0.0
    assert disagree_with_baseline([], "hap", "baseline") is None


def test_tracked_counts_only_admitted_batches():
    batches = [_batch("neither", {"a": False}, collides=True), _batch("neither", {"a": False}, jump=1.5),
               _batch("neither", {"a": False}), _batch("collision", {"a": True}, collides=True)]
    t = tracked_bad(batches, "a", epsilon=1.0)
    assert t["admitted_batches"] == 3 and t["tracked_arm_collides_or_jumps"] == 2 and t["fraction"] == 2 / 3
    assert t["tracked_arm_collides"] == 1 and t["tracked_jumps"] == 1


# ----------------------------------------------------------------------------- CLI
def full_records(path):
    return json.loads(path.read_text())["records"]


@pytest.mark.slow
def test_hap_audit_cli_on_a_coarse_roadmap(rm_file, tmp_path):
    out = tmp_path / "audit.json"
    rc, stdout, err = run_main("hap", "audit", "--task", TASK, "--episodes", "2", "--seed", "3",
                               "--roadmap", str(rm_file), "--out", str(out), "--json")
    assert rc == 0, err
    res = json.loads(stdout)
    assert (res["task"], res["episodes"], res["seed"]) == (TASK, 2, 3)
    assert set(res["constraints"]) == {"baseline", "hap", "baseline-paper", "hap-paper", "hap-paper-branch"}
    for name, c in res["constraints"].items():
        for k in ("recall", "false_alarm"):
            assert c[k] is None or 0.0 <= c[k] <= 1.0
        assert 0.0 <= c["demo_flagged"] <= 1.0 and 0.0 <= c["base_flagged"] <= 1.0
        assert c["allowed_poses"] > 0
        assert c["mode"] == ("paper" if "-paper" in name else "clearance")
        assert 0 <= c["arm_collisions"]["batches"] <= c["arm_collisions"]["admitted_batches"] <= res["batches"]
        assert 0.0 <= c["disagree_with_baseline"] <= 1.0
        # per exploration, the same figures over its own batches, which add up to the pooled ones
        per = c["by_exploration"]
        assert sum(per[x]["arm_collisions"]["batches"] for x in per) == c["arm_collisions"]["batches"]
        assert sum(per[x]["arm_collisions"]["admitted_batches"] for x in per) == c["arm_collisions"]["admitted_batches"]
    # the branch check only refuses more than the paper's HAP
    assert res["constraints"]["hap-paper-branch"]["allowed_poses"] == res["constraints"]["hap-paper"]["allowed_poses"]
    for rec in full_records(out):
        assert rec["flagged_whole"]["hap-paper-branch"] or not rec["flagged_whole"]["hap-paper"]
    for mode in ("", "-paper"):
        assert res["constraints"]["baseline" + mode]["disagree_with_baseline"] == 0.0
        assert res["constraints"]["hap" + mode]["allowed_poses"] <= res["constraints"]["baseline" + mode]["allowed_poses"]
    full = json.loads(out.read_text())
    assert len(full["records"]) == res["batches"] >= 2 * 2
    # The recall the command reports is the one its records give.
    coll = [b for b in full["records"] if b["outcome"] == "collision"]
    if coll:
        assert res["constraints"]["hap"]["recall"] == pytest.approx(np.mean([b["flagged"]["hap"] for b in coll]))


def test_hap_audit_bad_input(rm_file, tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a roadmap")
    for args, words in ((("--task", "CBL-Nope-v0"), "unknown task"),
                        (("--task", OTHER_TASK, "--roadmap", str(rm_file)), "built for"),
                        (("--task", TASK, "--roadmap", str(bad)), "not a readable"),
                        (("--task", TASK, "--episodes", "0"), "episodes")):
        rc, _, err = run_main("hap", "audit", *args)
        assert_one_line_error(rc, err)
        assert words in err, err
