"""SAC's critics with and without LayerNorm: the option changes the network, not the
checkpoint keys of the plain critics, and a saved agent restores exactly."""
import numpy as np
import torch
from torch import nn

from learner.sac import SAC, SACConfig


def _batch(rng, n=32, obs_dim=6, act_dim=5):
    return {"obs": rng.normal(size=(n, obs_dim)).astype(np.float32),
            "actions": rng.uniform(-1, 1, size=(n, act_dim)).astype(np.float32),
            "rewards": rng.normal(size=n).astype(np.float32),
            "next_obs": rng.normal(size=(n, obs_dim)).astype(np.float32),
            "dones": (rng.uniform(size=n) < 0.3).astype(np.float32)}


def test_plain_critics_keep_their_state_dict_keys():
    sac = SAC(6, 5, SACConfig(hidden=16, batch_size=32), device="cpu")
    assert set(sac.q1.state_dict()) == {f"net.{i}.{p}" for i in (0, 2, 4) for p in ("weight", "bias")}
    assert not any(isinstance(m, nn.LayerNorm) for m in sac.q1.modules())


def test_layer_norm_critics_train_and_restore():
    cfg = SACConfig(hidden=16, batch_size=32, critic_layer_norm=True, policy_delay=2)
    sac = SAC(6, 5, cfg, device="cpu", seed=3)
    assert sum(isinstance(m, nn.LayerNorm) for m in sac.q1_target.modules()) == 2
    rng = np.random.default_rng(0)
    for _ in range(4):
        out = sac.update(_batch(rng))
    assert np.isfinite(out["q_loss"]) and sac.updates == 4
    again = SAC(6, 5, SACConfig(**cfg.to_dict()), device="cpu", seed=99)
    again.load_state_dict(sac.state_dict())
    b = {k: torch.as_tensor(v) for k, v in _batch(rng).items()}
    for a, c in ((sac.q1, again.q1), (sac.q2_target, again.q2_target)):
        torch.testing.assert_close(a(b["obs"], b["actions"]), c(b["obs"], b["actions"]))
