"""CVPO's two steps (baselines/cvpo.py): the E-step meets its KL bound and its cost limit, the
M-step stays in its trust region."""

import math

import numpy as np
import pytest
import torch

from wmrmoe_ray.baselines.cvpo import (
    decoupled_kls,
    dual_step,
    e_step,
    m_step_loss,
    qc_limit_from_episode_cost,
)


def _values(seed=0, b=64, k=32):
    g = torch.Generator().manual_seed(seed)
    q_r = 10.0 * torch.randn(b, k, generator=g, dtype=torch.float64)
    q_c = (
        torch.rand(b, k, generator=g, dtype=torch.float64) * 4.0 + 0.5 * q_r / 10.0
    )  # reward and cost correlate
    return q_r, q_c


@pytest.mark.parametrize("kl_bound", [0.05, 0.3, 1.0])
def test_the_e_step_meets_its_kl_bound_and_uses_it(kl_bound):
    q_r, q_c = _values()
    out = e_step(q_r, q_c, kl_bound=kl_bound, qc_limit=1e6)  # no cost constraint
    assert out.kl <= kl_bound * 1.02 and out.kl >= kl_bound * 0.9  # active: greedier q is wanted
    assert out.lam == pytest.approx(0.0, abs=1e-6)
    np.testing.assert_allclose(out.weights.sum(dim=1).numpy(), 1.0, rtol=1e-9)
    # q puts more weight on the better actions: its expected reward beats the old policy's
    assert float((out.weights * q_r).sum(dim=1).mean()) > float(q_r.mean()) + 1.0


def test_the_e_step_meets_its_cost_limit_when_it_can():
    q_r, q_c = _values(1)
    free = e_step(q_r, q_c, kl_bound=0.5, qc_limit=1e6)
    limit = free.expected_qc - 0.2  # the unconstrained q spends more than this
    held = e_step(q_r, q_c, kl_bound=0.5, qc_limit=limit)
    assert held.lam > 0 and held.expected_qc <= limit + 1e-3
    assert held.kl <= 0.5 * 1.02
    # the price: less reward than without the limit
    assert float((held.weights * q_r).sum(1).mean()) < float((free.weights * q_r).sum(1).mean())


def test_the_e_step_keeps_its_kl_bound_when_the_cost_limit_cannot_be_met():
    """A tight or unreachable cost limit makes lam grow and eta stop at its box's edge, where the
    dual's solution had left q outside the KL ball (103 of 300 such cases, up to 27 times the
    bound); q is put back onto the ball with lam kept."""
    over, lams = [], []
    for seed in range(60):
        rng = np.random.default_rng(seed)
        b, k, scale = int(rng.choice([8, 32, 64])), int(rng.choice([4, 8, 16])), 10 ** rng.uniform(-2, 3)
        g = torch.Generator().manual_seed(seed)
        q_r = scale * torch.randn(b, k, generator=g, dtype=torch.float64)
        q_c = scale * torch.rand(b, k, generator=g, dtype=torch.float64)
        limit = float(q_c.mean()) * rng.uniform(0.0, 1.2)  # below the old policy's, often unreachable
        out = e_step(q_r, q_c, kl_bound=0.1, qc_limit=limit)
        over.append(out.kl / 0.1)
        lams.append(out.lam)
        np.testing.assert_allclose(out.weights.sum(dim=1).numpy(), 1.0, rtol=1e-9)
    assert max(over) <= 1.0 + 1e-6, max(over)
    assert min(over) >= 0.99  # and the ball is used, not shrunk
    assert max(lams) > 10.0  # the cost constraint was binding in some cases


def test_decoupled_kls_are_the_gaussian_kls():
    mu_o, s_o = torch.tensor([[0.0, 1.0]]), torch.tensor([[1.0, 0.5]])
    mu, s = torch.tensor([[0.5, 1.0]]), torch.tensor([[2.0, 0.5]])
    kl_mu, kl_sigma = decoupled_kls(mu_o, s_o, mu, s)
    ref_mu = torch.distributions.kl_divergence(
        torch.distributions.Normal(mu_o, s_o), torch.distributions.Normal(mu, s_o)
    ).sum()
    ref_sigma = torch.distributions.kl_divergence(
        torch.distributions.Normal(mu_o, s_o), torch.distributions.Normal(mu_o, s)
    ).sum()
    assert float(kl_mu) == pytest.approx(float(ref_mu)) and float(kl_sigma) == pytest.approx(float(ref_sigma))


def _fit(alpha_lr, steps=300, eps_mu=0.01, eps_sigma=1e-3):
    """Fit a free Gaussian (B states) to E-step weights that favour actions far from the old mean."""
    torch.manual_seed(0)
    b, k, a = 32, 64, 2
    mu_old, std_old = torch.zeros(b, a), torch.ones(b, a)
    u = mu_old[:, None] + std_old[:, None] * torch.randn(b, k, a)
    w = torch.softmax(4.0 * u[..., 0], dim=1)  # q: as far right on the first dimension as possible
    mu = torch.zeros(b, a, requires_grad=True)
    log_std = torch.zeros(b, a, requires_grad=True)
    opt = torch.optim.Adam([mu, log_std], lr=0.05)
    a_mu = a_sigma = 0.0
    for _ in range(steps):
        loss, kl_mu, kl_sigma = m_step_loss(u, w, mu, log_std.exp(), mu_old, std_old, a_mu, a_sigma)
        opt.zero_grad()
        loss.backward()
        opt.step()
        a_mu = dual_step(a_mu, float(kl_mu.detach()), eps_mu, alpha_lr)
        a_sigma = dual_step(a_sigma, float(kl_sigma.detach()), eps_sigma, alpha_lr)
    return decoupled_kls(mu_old, std_old, mu.detach(), log_std.detach().exp()), mu.detach()


def test_the_m_step_stays_in_its_trust_region():
    (kl_mu, kl_sigma), mu = _fit(alpha_lr=100.0)
    (free_mu, _), free = _fit(alpha_lr=0.0)  # multipliers held at 0: no trust region
    assert float(free_mu) > 20 * 0.01  # the weights pull the mean far away
    assert float(kl_mu) <= 0.01 * 1.5 and float(kl_sigma) <= 1e-3 * 1.5
    assert float(mu[:, 0].mean()) > 0.05  # it still moves toward q, within the region
    assert float(free[:, 0].mean()) > float(mu[:, 0].mean())


def test_the_cost_value_limit_of_an_episode_limit():
    assert qc_limit_from_episode_cost(2.0, 0.99, 200) == pytest.approx(2.0 / 200 * (1 - 0.99**200) / 0.01)
    assert qc_limit_from_episode_cost(2.0, 0.0, 1) == pytest.approx(2.0)
    assert math.isfinite(qc_limit_from_episode_cost(2.0, 0.99, 0))


def test_the_e_step_refuses_bad_shapes():
    with pytest.raises(ValueError, match=r"\(B, K\)"):
        e_step(torch.zeros(3), torch.zeros(3), 0.1, 1.0)
    with pytest.raises(ValueError, match="kl_bound"):
        e_step(torch.zeros(2, 3), torch.zeros(2, 3), 0.0, 1.0)
