"""SAC's critic ensemble: twin critics by default, LayerNorm and REDQ-sized ensembles as
options; the batched ensemble equals its members run one by one, and a saved agent
restores exactly; the actor's learning rate can fall over the budget."""
import numpy as np
import pytest
import torch

from learner.replay import ReplayBuffer
from learner.sac import SAC, EnsembleLayerNorm, EnsembleLinear, SACConfig


def _batch(rng, n=32, obs_dim=6, act_dim=5):
    return {"obs": rng.normal(size=(n, obs_dim)).astype(np.float32),
            "actions": rng.uniform(-1, 1, size=(n, act_dim)).astype(np.float32),
            "rewards": rng.normal(size=n).astype(np.float32),
            "next_obs": rng.normal(size=(n, obs_dim)).astype(np.float32),
            "dones": (rng.uniform(size=n) < 0.3).astype(np.float32)}


def test_default_critics_are_twins_without_layer_norm():
    sac = SAC(6, 5, SACConfig(hidden=16, batch_size=32), device="cpu")
    assert sac.critic.n == 2
    assert not any(isinstance(m, EnsembleLayerNorm) for m in sac.critic.modules())
    b = {k: torch.as_tensor(v) for k, v in _batch(np.random.default_rng(0)).items()}
    q = sac.critic(b["obs"], b["actions"])
    assert q.shape == (2, 32) and not torch.allclose(q[0], q[1])  # independent members


def test_ensemble_equals_its_members_one_by_one():
    sac = SAC(6, 5, SACConfig(hidden=16, n_critics=5, critic_layer_norm=True), device="cpu")
    b = {k: torch.as_tensor(v) for k, v in _batch(np.random.default_rng(1)).items()}
    q = sac.critic(b["obs"], b["actions"])
    x = torch.cat([(b["obs"] - sac.critic.obs_mean) * sac.critic.obs_scale, b["actions"]], -1)
    for i in range(5):
        h = x
        for layer in sac.critic.net:
            if isinstance(layer, EnsembleLinear):
                h = h @ layer.weight[i] + layer.bias[i]
            elif isinstance(layer, EnsembleLayerNorm):
                h = torch.nn.functional.layer_norm(h, h.shape[-1:]) * layer.weight[i] + layer.bias[i]
            else:
                h = torch.relu(h)
        torch.testing.assert_close(q[i], h.squeeze(-1))


def test_bad_critic_subset_is_refused():
    with pytest.raises(ValueError, match="critic_subset"):
        SAC(6, 5, SACConfig(n_critics=2, critic_subset=3), device="cpu")


@pytest.mark.parametrize("n_critics", [2, 10])
def test_layer_norm_critics_train_and_restore(n_critics):
    cfg = SACConfig(hidden=16, batch_size=32, critic_layer_norm=True, policy_delay=2, n_critics=n_critics)
    sac = SAC(6, 5, cfg, device="cpu", seed=3)
    assert sum(isinstance(m, EnsembleLayerNorm) for m in sac.critic_target.modules()) == 2
    rng = np.random.default_rng(0)
    before = {k: v.clone() for k, v in sac.critic.state_dict().items()}
    for _ in range(4):
        out = sac.update(_batch(rng))
    assert np.isfinite(out["q_loss"]) and sac.updates == 4
    assert any(not torch.equal(before[k], v) for k, v in sac.critic.state_dict().items())
    again = SAC(6, 5, SACConfig(**cfg.to_dict()), device="cpu", seed=99)
    again.load_state_dict(sac.state_dict())
    b = {k: torch.as_tensor(v) for k, v in _batch(rng).items()}
    for a, c in ((sac.critic, again.critic), (sac.critic_target, again.critic_target)):
        torch.testing.assert_close(a(b["obs"], b["actions"]), c(b["obs"], b["actions"]))


def test_observation_normaliser_is_fitted_once_from_the_first_batch():
    sac = SAC(6, 5, SACConfig(hidden=16, batch_size=32, normalize_obs=True), device="cpu")
    rng = np.random.default_rng(2)
    first = _batch(rng)
    first["obs"] = (first["obs"] * 0.05 + 0.4).astype(np.float32)  # metres: 0.4 +- 0.05
    first["obs"][:, 5] = 0.1  # a constant entry: its scale stops at the floor
    sac.update(first)
    mean, scale = sac.actor.obs_mean.clone(), sac.actor.obs_scale.clone()
    np.testing.assert_allclose(mean.numpy(), first["obs"].mean(0), rtol=1e-5)
    np.testing.assert_allclose(scale[:5].numpy(), 1 / first["obs"][:, :5].std(0, ddof=1), rtol=1e-4)
    assert scale[5] == pytest.approx(1 / sac.config.obs_std_floor)
    for net in (sac.critic, sac.critic_target):
        assert torch.equal(net.obs_mean, mean) and torch.equal(net.obs_scale, scale)
    sac.update(_batch(rng))  # later batches leave it as it is
    assert torch.equal(sac.actor.obs_mean, mean)
    again = SAC(6, 5, SACConfig(hidden=16, batch_size=32, normalize_obs=True), device="cpu")
    again.load_state_dict(sac.state_dict())  # the normaliser travels with the weights
    assert torch.equal(again.actor.obs_scale, scale)
    assert again.normalizer_fitted
    part = SAC(6, 5, SACConfig(hidden=16, batch_size=32, normalize_obs=True, standardize_dims=4), device="cpu")
    part.update(first)  # entries 4 and 5 keep the fixed input scale
    np.testing.assert_allclose(part.actor.obs_mean[:4].numpy(), first["obs"][:, :4].mean(0), rtol=1e-5)
    assert torch.all(part.actor.obs_mean[4:] == 0) and torch.all(part.actor.obs_scale[4:] == part.config.input_scale)


@pytest.mark.slow  # 1,500 updates
def test_sac_learns_a_continuous_bandit():
    """Reward -(a - target(s))^2 with target = 0.6 * s: SAC's deterministic action must find it."""
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    sac = SAC(1, 1, SACConfig(batch_size=64, gamma=0.0, lr=1e-3, hidden=64), device="cpu", seed=0)
    buf = ReplayBuffer(5000, 1, 1)

    def reward(s, a):
        return -float((a[0] - 0.6 * s[0]) ** 2)

    def mean_return(policy):
        ss = np.linspace(-1, 1, 21)[:, None].astype(np.float32)
        return np.mean([reward(s, policy(s)) for s in ss])

    before = mean_return(lambda s: sac.act(s, deterministic=True))
    for i in range(1500):
        s = rng.uniform(-1, 1, 1).astype(np.float32)
        a = sac.act(s)
        buf.add(s, a, reward(s, a), s, 1.0)
        if len(buf) >= 64:
            sac.update(buf.sample(64))
    after = mean_return(lambda s: sac.act(s, deterministic=True))
    assert after > -0.01 and after > before


def test_actor_learning_rate_falls_linearly_over_the_budget():
    sac = SAC(6, 5, SACConfig(actor_lr=1e-3, actor_lr_final_fraction=0.1, hidden=16), seed=0)
    lr = lambda: sac.actor_opt.param_groups[0]["lr"]  # noqa: E731
    assert lr() == pytest.approx(1e-3)
    sac.set_progress(0.5)
    assert lr() == pytest.approx(5.5e-4)
    sac.set_progress(2.0)  # past the budget: held at the final fraction
    assert lr() == pytest.approx(1e-4)
    assert sac.q_opt.param_groups[0]["lr"] == pytest.approx(3e-4)  # the critics keep theirs
    constant = SAC(6, 5, SACConfig(actor_lr=1e-3, hidden=16), seed=0)
    constant.set_progress(0.9)
    assert constant.actor_opt.param_groups[0]["lr"] == pytest.approx(1e-3)
