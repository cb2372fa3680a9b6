"""Few-shot refinement on one IC (`cbl refine`): it rescues an IC the GMM fails on a tiny
budget, keeps a success, and refuses bad input with one line."""
import json

import numpy as np
import pytest

import actors  # noqa: F401
from actors.envs import eval_ic_seed
from actors.episode_rollout import run_episode
from actors.methods import make_method_env
from actors.skill_episode import default_config
from actors.skills import base_skill_model
from bridge.few_shot import FewShotConfig, refine
from cbl_core.errors import CBLError
from helpers import assert_one_line_error, run_main

# simulator episodes, demonstrations or training: not in make test-fast
pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("small_world")]

TASK = "CBL-CubePushSimple-v0"
KEYS = {"task", "ic_seed", "episodes", "success_by_episode", "first_success", "seconds"}


def _gmm_outcomes(n: int) -> list:
    """(IC seed, the GMM's success) for the first n evaluation ICs of seed 0."""
    model = base_skill_model(TASK)
    env = make_method_env(TASK, "sac-gmm", model, default_config(TASK))
    zero = np.zeros(env.action_space.shape, np.float32)
    out = [(eval_ic_seed(0, i), run_episode(env, eval_ic_seed(0, i), lambda o: zero)["success"]) for i in range(n)]
    env.close()
    return out


def test_tiny_refinement_rescues_an_ic_the_gmm_fails():
    outcomes = _gmm_outcomes(12)
    failing = [s for s, ok in outcomes if not ok]
    assert failing, "the GMM succeeds on every IC tried: no IC to rescue"
    res = refine(TASK, None, failing[0], episodes=2, method="sac-gmm")
    assert KEYS <= set(res) and res["episodes"] == 2 and len(res["success_by_episode"]) == 2
    assert res["zero_shot"] is False  # the untrained policy is the GMM: it fails here too
    assert res["first_success"] is not None, res  # and two refinement episodes rescue it
    assert res["success_by_episode"][res["first_success"] - 1:] == [True] * (3 - res["first_success"])


def test_a_success_is_kept_without_updates():
    ok_seed = next(s for s, ok in _gmm_outcomes(12) if ok)
    res = refine(TASK, None, ok_seed, episodes=3, method="sac-gmm",
                 config=FewShotConfig(updates_per_episode=10_000))  # would take minutes if it ran
    assert res["zero_shot"] and res["success_by_episode"] == [True] * 3 and res["first_success"] == 1
    assert res["seconds"] < 60


def test_a_success_must_hold_on_every_variant_of_the_ic():
    """The bridge's check against perception's error: a skill that succeeds on the IC but
    not on one of its variants (here the cube far from where the skill pushes) is no success."""
    from bridge.few_shot import FewShotRefiner

    ok_seed = next(s for s, ok in _gmm_outcomes(12) if ok)
    refiner = FewShotRefiner(TASK, None, "sac-gmm", FewShotConfig(updates_per_episode=4))
    try:
        refiner.env.reset(seed=ok_seed)
        u = refiner.env.env.unwrapped
        ic = {"cube_xy": u.cube.pose.p[0, :2].tolist(), "goal_xy": u.goal_xy().tolist(),
              "robot_qpos": u.agent.robot.get_qpos()[0].tolist()}
        alone = refiner.run(ok_seed, 1, initial_condition=ic)
        far = dict(ic, cube_xy=[ic["cube_xy"][0], ic["cube_xy"][1] + 0.10])  # 10 cm beside the goal
        both = refiner.run(ok_seed, 1, initial_condition=ic, variants=[far])
    finally:
        refiner.close()
    assert alone["zero_shot"] and alone["success_by_episode"] == [True]
    assert not both["zero_shot"] and both["success_by_episode"] == [False]


def test_refine_contract_and_bad_input(tmp_path):
    with pytest.raises(CBLError, match="episodes"):
        refine(TASK, None, 1, episodes=0, method="sac-gmm")
    with pytest.raises(CBLError, match="plain SAC"):
        refine(TASK, None, 1, episodes=1, method="sac")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    for args, why in ((["--task", "Nope-v0"], "unknown task"),
                      (["--task", TASK, "--checkpoint", str(tmp_path / "missing.pt")], "not found"),
                      (["--task", TASK, "--checkpoint", str(tmp_path / "junk.pt")], "not a readable checkpoint"),
                      (["--task", TASK, "--episodes", "0"], "episodes")):
        rc, _, err = run_main("refine", "--ic-seed", "1", *args)
        assert_one_line_error(rc, err)
        assert why in err
    rc, _, err = run_main("refine", "--task", TASK, "--ic-seed", "-3")
    assert_one_line_error(rc, err)


def test_refine_cli_prints_the_contract():
    # The cache the tests above filled (6 demonstrations), so the command records none.
    rc, out, err = run_main("refine", "--task", TASK, "--method", "sac-gmm", "--ic-seed", str(eval_ic_seed(0, 0)),
                            "--episodes", "1", "--json")
    assert rc == 0, err
    res = json.loads(out)
    assert KEYS <= set(res) and res["episodes"] == 1 and isinstance(res["success_by_episode"][0], bool)

