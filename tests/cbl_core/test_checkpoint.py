"""Checkpoints: atomic torch files that load with weights_only, round-trip SAC, and are
refused with one line when they are for another task, missing, corrupt or non-finite."""
import numpy as np
import pytest

from cbl_core.errors import CBLError
from cbl_core.checkpoint import load_checkpoint, policy_from_checkpoint, save_checkpoint
from learner.sac import SAC

TASK = "CBL-CubePushSimple-v0"
THETA_DIM = 35


def test_checkpoint_round_trip_and_rejections(tmp_path):
    sac = SAC(6, THETA_DIM, device="cpu")
    payload = {"task": TASK, "method": "sac-gmm", "skill_model": {"k": 5},
               "episode_config": {"batch_steps": 40}, "sac_config": sac.config.to_dict(),
               "sac": sac.state_dict(), "counters": {"episodes": 1}}
    save_checkpoint(tmp_path / "p.pt", payload)
    data = load_checkpoint(tmp_path / "p.pt", task=TASK, method="sac-gmm")
    sac2 = SAC(6, THETA_DIM, device="cpu", seed=9)
    sac2.load_state_dict(data["sac"])
    obs = np.zeros(6, np.float32)
    np.testing.assert_array_equal(sac.act(obs, True), sac2.act(obs, True))
    with pytest.raises(CBLError, match="CBL-DrawerPull-v0"):
        load_checkpoint(tmp_path / "p.pt", task="CBL-DrawerPull-v0")
    with pytest.raises(CBLError, match="not found"):
        load_checkpoint(tmp_path / "none.pt")
    (tmp_path / "junk.pt").write_bytes(b"garbage")
    with pytest.raises(CBLError):
        load_checkpoint(tmp_path / "junk.pt")
    bad = dict(payload)
    bad["sac"] = sac.state_dict()
    bad["sac"]["actor"]["mean.weight"][0, 0] = float("nan")
    save_checkpoint(tmp_path / "nan.pt", bad)
    with pytest.raises(CBLError, match="NaN"):
        load_checkpoint(tmp_path / "nan.pt")


def test_policy_from_checkpoint_takes_the_best_or_the_final_actor(tmp_path):
    sac = SAC(6, THETA_DIM, device="cpu", seed=1)
    best = {k: v.clone() + 0.5 for k, v in sac.actor.state_dict().items()}
    data = {"sac": sac.state_dict(), "sac_config": sac.config.to_dict(), "actor_best": best}
    obs = np.full(6, 0.1, np.float32)
    final = policy_from_checkpoint(data, "final").act(obs, True)
    np.testing.assert_array_equal(final, sac.act(obs, True))
    assert not np.allclose(policy_from_checkpoint(data, "best").act(obs, True), final)
    data["actor_best"] = {"mean.weight": best["mean.weight"]}  # a damaged file: one line, no traceback
    with pytest.raises(CBLError, match="does not fit"):
        policy_from_checkpoint(data, "best")
