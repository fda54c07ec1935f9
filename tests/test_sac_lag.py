import dataclasses

import pytest
import torch

from wmrmoe_ray.core.protocols import LatentActor
from wmrmoe_ray.core.sac_lag import ExpertConfig, LongTermExpert
from wmrmoe_ray.core.strict_config import ConfigError, from_mapping
from wmrmoe_ray.core.world_model import RSSMWorldModel, WorldModelConfig

WM_CFG = WorldModelConfig(
    deter=16, stoch_groups=4, stoch_classes=4, hidden=16, layers=1, head_hidden=16, bins=15
)
CFG = ExpertConfig(hidden=16, layers=1, critic_hidden=16, critic_layers=1, horizon=5)
B = 6


pytestmark = pytest.mark.usefixtures("one_thread")


def setup(cfg=CFG, seed=0):
    torch.manual_seed(seed)
    wm = RSSMWorldModel(WM_CFG)
    expert = LongTermExpert(wm.feat_dim, cfg)
    obs = torch.rand(B, 3, WM_CFG.obs_dim) * 2 - 1
    first = torch.zeros(B, 3, dtype=torch.bool)
    first[:, 0] = True
    posts, _ = wm.observe(obs, torch.rand(B, 3, 2) * 2 - 1, first)
    start = {k: v[:, -1] for k, v in posts.items()}
    return wm, expert, start


def test_implements_the_actor_protocol_and_shapes():
    wm, expert, start = setup()
    assert isinstance(expert, LatentActor) and isinstance(expert.actor, LatentActor)
    traj = expert.imagine(wm, start, generator=torch.Generator().manual_seed(0))
    h = CFG.horizon
    assert traj.feat.shape == (B, h + 1, wm.feat_dim)
    assert traj.action.shape == (B, h, 2) and traj.action.abs().max() <= 1.0
    assert traj.log_prob.shape == traj.reward.shape == traj.cost.shape == traj.cont.shape == (B, h)
    a = expert.sample(torch.randn(4, 7, wm.feat_dim))
    assert a.shape == (4, 7, 2) and a.abs().max() <= 1.0
    v_r, v_c = expert.values(torch.randn(4, 7, wm.feat_dim))
    assert v_r.shape == v_c.shape == (4, 7)


@pytest.mark.parametrize("objective", ["value", "lambda_return"])
def test_actor_loss_gives_zero_gradient_to_the_world_model_and_critics(objective):
    wm, expert, start = setup(dataclasses.replace(CFG, actor_objective=objective))
    traj = expert.imagine(wm, start)
    loss, metrics = expert.actor_loss(traj, lagrange_lambda=0.7)
    loss.backward()
    for name, p in [*wm.named_parameters(), *expert.critic_r.named_parameters()]:
        assert p.grad is None or p.grad.abs().max() == 0, name
    for p in expert.critic_c.parameters():
        assert p.grad is None or p.grad.abs().max() == 0
    # ... while every actor parameter gets one, and the freeze is undone afterwards
    for name, p in expert.actor.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert all(p.requires_grad for p in wm.parameters())
    assert all(p.requires_grad for p in expert.critic_parameters())
    assert all(k.startswith("actor/") for k in metrics)


def test_actor_gradient_flows_through_the_dynamics():
    # the actor's gradient includes the path a_k -> s_{k+1} -> v(s_{k+1}); with the entropy bonus
    # off, horizon 1 and the value of s_1 as the only objective, it is non-zero only through img_step
    wm, expert, start = setup(dataclasses.replace(CFG, horizon=1, entropy=0.0))
    traj = expert.imagine(wm, start)
    loss, _ = expert.actor_loss(traj, 0.0)
    loss.backward()
    assert expert.actor.net.out.weight.grad.abs().sum() > 0


def test_critic_loss_gradients_and_targets_untouched():
    wm, expert, start = setup()
    traj = expert.imagine(wm, start)
    loss, metrics = expert.critic_loss(traj)
    assert torch.isfinite(loss)
    loss.backward()
    for name, p in [*expert.critic_r.named_parameters(), *expert.critic_c.named_parameters()]:
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    for p in [*expert.target_r.parameters(), *expert.target_c.parameters(), *expert.actor.parameters()]:
        assert p.grad is None
    for p in wm.parameters():
        assert p.grad is None or p.grad.abs().max() == 0
    assert "critic/cost_value_start" in metrics and all(k.startswith("critic/") for k in metrics)


def test_sg_lambda():
    wm, expert, start = setup()
    traj = expert.imagine(wm, start)
    lam = torch.tensor(1.5, requires_grad=True)
    loss, _ = expert.actor_loss(traj, lam)
    loss.backward(retain_graph=True)
    assert lam.grad is None
    # the loss is affine in lambda with slope E[w v^c] (lambda enters only as a constant factor)
    l0 = expert.actor_loss(traj, 0.0)[0].item()
    l1 = expert.actor_loss(traj, 1.0)[0].item()
    l3 = expert.actor_loss(traj, 3.0)[0].item()
    assert l3 - l0 == pytest.approx(3 * (l1 - l0), rel=1e-4, abs=1e-6)


def test_ema_target_update():
    _, expert, _ = setup()
    before = [p.clone() for p in expert.target_r.parameters()]
    with torch.no_grad():
        for p in expert.critic_r.parameters():
            p.add_(1.0)
    expert.update_targets(tau=0.25)
    for old, online, target in zip(
        before, expert.critic_r.parameters(), expert.target_r.parameters(), strict=True
    ):
        torch.testing.assert_close(target, 0.75 * old + 0.25 * online)
    expert.update_targets(tau=1.0)
    for online, target in zip(expert.critic_c.parameters(), expert.target_c.parameters(), strict=True):
        torch.testing.assert_close(target, online)


def test_log_prob_is_a_normalised_density_and_matches_sampling():
    _, expert, _ = setup()
    feat = torch.randn(1, WM_CFG.deter + 16)
    a, logp = expert.actor.rsample(feat.expand(5, -1), torch.Generator().manual_seed(0))
    torch.testing.assert_close(expert.actor.log_prob(feat.expand(5, -1), a), logp, rtol=1e-4, atol=1e-4)
    n = 400
    grid = (torch.arange(n) + 0.5) / n * 2 - 1
    aa = torch.stack(torch.meshgrid(grid, grid, indexing="ij"), -1).reshape(-1, 2)
    dens = expert.actor.log_prob(feat.expand(aa.shape[0], -1), aa).exp()
    assert (dens.sum() * (2 / n) ** 2).item() == pytest.approx(1.0, abs=0.02)


def test_same_generator_same_trajectory():
    wm, expert, start = setup()
    t1 = expert.imagine(wm, start, generator=torch.Generator().manual_seed(5))
    t2 = expert.imagine(wm, start, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(t1.action, t2.action)
    torch.testing.assert_close(t1.feat, t2.feat)


def test_config_is_strict():
    with pytest.raises(ConfigError, match="gamma"):
        from_mapping(ExpertConfig, {"gama": 0.9})
    with pytest.raises(ConfigError, match="actor_objective"):
        from_mapping(ExpertConfig, {"actor_objective": "q"})
