"""Router output, candidate split, target rectification and L_gate (paper III-B, III-E)."""

import math

import pytest
import torch

from wmrmoe_ray.core.experts import MEMORY, RL, RULE, PlannerMemory
from wmrmoe_ray.core.gmm import GMM
from wmrmoe_ray.core.router import (
    Router,
    RouterConfig,
    advantage_weights,
    gate_loss,
    rectification_weight,
    rectify_targets,
    slot_experts,
    split_budget,
    summarize_memory,
    summary_dim,
)
from wmrmoe_ray.core.strict_config import ConfigError, from_mapping

F_DIM = 10


def _inputs(batch=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(batch, F_DIM, generator=g),
        torch.randn(batch, summary_dim(), generator=g),
        torch.randn(batch, generator=g),
    )


def test_router_output_is_on_the_simplex_and_masks_disabled_experts():
    router = Router(F_DIM).requires_grad_(False)
    w = router(*_inputs())
    assert w.shape == (6, 3)
    assert bool((w >= 0).all()) and torch.allclose(w.sum(-1), torch.ones(6))
    masked = router(*_inputs(), enabled=torch.tensor([True, False, True]))
    assert bool((masked[:, MEMORY] == 0).all())
    assert torch.allclose(masked.sum(-1), torch.ones(6))
    # the small output init starts the router near uniform
    assert float((w - 1 / 3).abs().max()) < 0.1


def test_summary_of_the_previous_gmm():
    H, A = 3, 2
    means = torch.tensor([[[0.1, 0.2, 0.3, 0.4, 0.5, 0.6], [-0.1, -0.2, -0.3, -0.4, -0.5, -0.6]]])
    var = torch.full((1, 2, H * A), 0.04)
    mem = PlannerMemory(
        GMM(torch.tensor([[0.5, 0.5]]), means, var), torch.tensor([3.0]), torch.tensor([True]), H, A
    )
    s = summarize_memory(mem, 1, A)
    assert s.shape == (1, summary_dim(A)) == (1, 7)
    assert float(s[0, 0]) == 1.0  # valid
    assert torch.allclose(s[0, 1:3], torch.zeros(2), atol=1e-7)  # step-1 mixture mean: +-(0.3, 0.4) average
    assert torch.allclose(s[0, 3:5], torch.sqrt(0.04 + torch.tensor([0.3, 0.4]) ** 2))  # total std
    assert math.isclose(float(s[0, 5]), 0.5 * math.log(0.04), rel_tol=1e-6)  # mean log std
    assert math.isclose(float(s[0, 6]), 1.0, rel_tol=1e-6)  # H(pi) / ln M for equal weights
    assert torch.equal(summarize_memory(None, 2, A), torch.zeros(2, 7))
    assert torch.equal(summarize_memory(mem.reset(torch.tensor([True])), 1, A), torch.zeros(1, 7))


@pytest.mark.parametrize("n", [1, 2, 7, 64, 127, 1000, 4096])
def test_budget_split_sums_to_n(n):
    w = torch.softmax(torch.randn(50, 3, generator=torch.Generator().manual_seed(n)) * 3, -1)
    for min_share in (0.0, 0.05):
        counts = split_budget(w, n, min_share)
        assert counts.dtype == torch.long
        assert bool((counts.sum(-1) == n).all())
        assert bool((counts >= 0).all())
        # largest remainder: every count is within 1 of its exact share
        target = n * (min_share + (1 - 3 * min_share) * w.double())
        assert bool(((counts - target).abs() < 1.0).all())


def test_budget_split_rounding_is_deterministic_and_documented():
    assert split_budget(torch.tensor([[0.5, 0.3, 0.2]]), 7).tolist() == [[4, 2, 1]]  # 3.5, 2.1, 1.4
    assert split_budget(torch.full((1, 3), 1 / 3), 257).tolist() == [[86, 86, 85]]  # ties: lower index
    assert split_budget(torch.tensor([[1.0, 0.0, 0.0]]), 100, min_share=0.05).tolist() == [[90, 5, 5]]
    off = torch.tensor([True, True, False])
    assert split_budget(torch.tensor([[0.2, 0.3, 0.5]]), 10, enabled=off).tolist() == [[4, 6, 0]]
    assert split_budget(torch.tensor([[0.2, 0.3, 0.5]]), 10, 0.1, enabled=off).tolist() == [[4, 6, 0]]


def test_slot_layout():
    expert, pos = slot_experts(torch.tensor([[2, 0, 3], [1, 3, 1]]))
    assert expert.tolist() == [[RL, RL, RULE, RULE, RULE], [RL, MEMORY, MEMORY, MEMORY, RULE]]
    assert pos.tolist() == [[0, 1, 0, 1, 2], [0, 0, 1, 2, 0]]


def test_rectification_formula():
    cfg = RouterConfig(u_threshold=0.2, u_temperature=0.05)
    u = torch.tensor([-1.0, 0.2, 0.25, 0.2 + 0.05 * 20])
    sigma = rectification_weight(u, cfg)
    expected = 1 / (1 + torch.exp(-(u - 0.2) / 0.05))
    assert torch.allclose(sigma, expected)
    assert float(sigma[1]) == 0.5 and float(sigma[3]) > 1 - 1e-8 and float(sigma[0]) < 1e-10
    y_raw = torch.tensor([[0.6, 0.4, 0.0]] * 4)
    y = rectify_targets(y_raw, sigma)
    assert torch.allclose(y, (1 - sigma[:, None]) * y_raw + sigma[:, None] * torch.tensor([0.0, 0.0, 1.0]))
    assert torch.allclose(y.sum(-1), torch.ones(4))
    assert torch.allclose(y[3], torch.tensor([0.0, 0.0, 1.0]), atol=1e-7)
    assert torch.allclose(y[0], y_raw[0])
    assert torch.equal(rectify_targets(y_raw, sigma, rule_enabled=False), y_raw)


def test_advantage_weights():
    cfg = RouterConfig(adv_min=0.1, adv_max=3.0)
    a = advantage_weights(torch.tensor([1.0, 3.0, -2.0, 0.0]), cfg)
    # positive parts 1, 3, 0, 0 -> mean 1 -> 1, 3, 0 (floored to 0.1), 0 (0.1)
    assert torch.allclose(a, torch.tensor([1.0, 3.0, 0.1, 0.1]))
    # 0, 0, 0, 1 -> mean 0.25 -> 4 for the last, capped at 3
    assert advantage_weights(torch.tensor([0.0, 0.0, 0.0, 1.0]), cfg).tolist() == pytest.approx(
        [0.1, 0.1, 0.1, 3.0]
    )


def _fixed_router(logits, cfg):
    """A router whose output is softmax(logits) whatever the input (output layer: 0 weight, bias)."""
    router = Router(F_DIM, cfg=cfg)
    last = [m for m in router.net.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.tensor(logits))
    return router


def test_gate_loss_numbers():
    cfg = RouterConfig(entropy_bonus=0.1, u_threshold=0.0, u_temperature=0.1, adv_min=0.0, adv_max=10.0)
    router = _fixed_router([math.log(0.5), math.log(0.3), math.log(0.2)], cfg)
    feat, g, u_prev = _inputs(batch=2)
    y_raw = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    unc = torch.tensor([-5.0, 0.0])  # sigma: ~0, exactly 0.5
    adv_raw = torch.tensor([1.0, 3.0])  # normalised by the mean 2 -> A = 0.5, 1.5
    total, metrics = gate_loss(router, feat, g, u_prev, y_raw, unc, adv_raw)
    s0 = 1 / (1 + math.exp(50.0))
    ce0 = -((1 - s0) * math.log(0.5) + s0 * math.log(0.2))
    ce1 = -(0.5 * math.log(0.3) + 0.5 * math.log(0.2))
    ent = -(0.5 * math.log(0.5) + 0.3 * math.log(0.3) + 0.2 * math.log(0.2))
    expected = 0.5 * ((0.5 * ce0 - 0.1 * ent) + (1.5 * ce1 - 0.1 * ent))
    assert math.isclose(float(total.detach()), expected, rel_tol=1e-5)
    assert math.isclose(metrics["router/entropy"], ent, rel_tol=1e-5)
    assert math.isclose(metrics["router/sigma"], 0.25, rel_tol=1e-4)
    assert all(k.startswith("router/") for k in metrics)


def _batch(n=8, seed=0):
    feat, g, u_prev = _inputs(batch=n, seed=seed)
    gen = torch.Generator().manual_seed(seed + 1)
    y_raw = torch.softmax(torch.randn(n, 3, generator=gen), -1)
    return feat, g, u_prev, y_raw, torch.randn(n, generator=gen), torch.rand(n, generator=gen)


def test_zero_loss_weight_gives_zero_loss_and_gradients_are_finite_everywhere():
    batch = _batch()
    zero = Router(F_DIM, cfg=RouterConfig(loss_weight=0.0))
    total, _ = gate_loss(zero, *batch)
    assert float(total.detach()) == 0.0
    router = Router(F_DIM)
    total, _ = gate_loss(router, *batch)
    total.backward()
    for name, p in router.named_parameters():
        assert p.grad is not None and bool(torch.isfinite(p.grad).all()), name
        assert float(p.grad.abs().sum()) > 0, f"{name} gets no gradient"
    # a masked (ablated) expert: still finite, and nothing flows into its logit
    router.zero_grad()
    total, _ = gate_loss(router, *batch, enabled=torch.tensor([True, True, False]))
    total.backward()
    assert bool(torch.isfinite(total))
    assert all(bool(torch.isfinite(p.grad).all()) for p in router.parameters())


def test_entropy_bonus_sign():
    batch = _batch()
    # same weights, beta 0 vs 0.5: the bonus lowers the loss by exactly beta * mean H(w)
    a = Router(F_DIM, cfg=RouterConfig(entropy_bonus=0.0))
    b = Router(F_DIM, cfg=RouterConfig(entropy_bonus=0.5))
    b.load_state_dict(a.state_dict())
    la, ma = gate_loss(a, *batch)
    lb, _ = gate_loss(b, *batch)
    assert math.isclose(float((la - lb).detach()), 0.5 * ma["router/entropy"], rel_tol=1e-5)
    # with only the bonus (A = 0), a gradient step makes a peaked router more uniform
    cfg = RouterConfig(entropy_bonus=1.0, adv_min=0.0, adv_max=1.0)
    peaked = _fixed_router([3.0, 0.0, -2.0], cfg)
    feat, g, u_prev, y_raw, unc, _ = batch
    zeros = torch.zeros(len(feat))
    opt = torch.optim.SGD(peaked.parameters(), lr=0.1)
    before, _ = gate_loss(peaked, feat, g, u_prev, y_raw, unc, zeros)
    opt.zero_grad()
    before.backward()
    opt.step()
    with torch.no_grad():
        _, m0 = gate_loss(_fixed_router([3.0, 0.0, -2.0], cfg), feat, g, u_prev, y_raw, unc, zeros)
        _, m1 = gate_loss(peaked, feat, g, u_prev, y_raw, unc, zeros)
    assert m1["router/entropy"] > m0["router/entropy"]


def test_router_config_is_strict():
    with pytest.raises(ConfigError, match=r"unknown config key 'entropy'.*'entropy_bonus'"):
        from_mapping(RouterConfig, {"entropy": 0.1})
    with pytest.raises(ConfigError, match=r"router\.min_share"):
        from_mapping(RouterConfig, {"min_share": 0.5})
    with pytest.raises(ConfigError, match="lower adv_min"):
        from_mapping(RouterConfig, {"adv_min": 2.0, "adv_max": 1.0})
