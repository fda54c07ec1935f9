"""The two steps of CVPO (Liu et al. 2022, "Constrained Variational Policy Optimization for Safe
Reinforcement Learning"), in torch and scipy only (no Ray): the learner of ``--algo cvpo`` is to be
built on these.

**E-step.** For each state ``s_i`` of a batch, ``K`` actions ``a_ij`` drawn from the old policy with
their reward and cost values ``Q_r(s_i, a_ij)``, ``Q_c(s_i, a_ij)``. The non-parametric policy
``q(a|s)`` maximises ``E_q[Q_r]`` subject to ``KL(q || pi_old) <= eps`` and
``E_q[Q_c] <= qc_limit``; its solution is ``q_ij ∝ exp((Q_r - lam Q_c) / eta)`` over the samples,
with ``(eta, lam)`` minimising the convex dual

.. math::

    g(\\eta, \\lambda) = \\eta\\,\\epsilon + \\lambda\\,q_c + \\eta\\,\\frac{1}{B}\\sum_i
        \\log \\frac{1}{K}\\sum_j \\exp\\big((Q_r(s_i, a_{ij}) - \\lambda Q_c(s_i, a_{ij}))/\\eta\\big)

over ``eta > 0, lam >= 0`` (solved with L-BFGS-B on its exact gradient from the last solution; FSRL
uses SLSQP on finite differences, which stops early where the two gradients differ in scale). Where
the cost limit cannot be met inside the KL ball the solver's solution leaves it (lam large, eta at
the edge of its box); eta is then raised with lam kept until ``KL <= epsilon`` again, so the
E-step always meets its bound.

**M-step.** A parametric Gaussian ``pi_theta = N(mu, sigma)`` (the pre-squash Gaussian of a tanh
policy: the squashing does not change a KL) fits ``q`` by weighted maximum likelihood within a trust
region around ``pi_old = N(mu_o, sigma_o)``, with the mean and the covariance decoupled (MPO's way):
the mean is fitted with the old sigma and the sigma with the old mean, and

.. math::

    L = -\\frac{1}{B}\\sum_{ij} q_{ij}\\big[\\log N(u_{ij}; \\mu, \\sigma_o)
        + \\log N(u_{ij}; \\mu_o, \\sigma)\\big]
        + \\alpha_\\mu (KL_\\mu - \\epsilon_\\mu)
        + \\alpha_\\sigma (KL_\\sigma - \\epsilon_\\sigma)

with ``KL_mu = KL(N(mu_o, sigma_o) || N(mu, sigma_o))``, ``KL_sigma = KL(N(mu_o, sigma_o) ||
N(mu_o, sigma))`` (batch means) and the multipliers ``alpha`` raised while their KL exceeds its
bound and lowered otherwise (never below 0).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class EStep:
    weights: torch.Tensor  # (B, K) q over each state's samples, rows sum to 1
    eta: float
    lam: float
    kl: float  # mean over states of KL(q || uniform over the K samples): KL(q || pi_old) estimated
    expected_qc: float  # mean over states of E_q[Q_c]
    dual: float  # g(eta, lam) at the solution


def _dual(
    x: np.ndarray, qr: np.ndarray, qc: np.ndarray, kl_bound: float, qc_limit: float
) -> tuple[float, np.ndarray]:
    """``g(eta, lam)`` and its exact gradient: ``dg/deta = eps - KL(q || pi_old)``,
    ``dg/dlam = q_c - E_q[Q_c]`` (finite differences fail where the two scales differ)."""
    eta, lam = float(x[0]), float(x[1])
    z = (qr - lam * qc) / eta
    zmax = z.max(axis=1, keepdims=True)
    e = np.exp(z - zmax)
    lme = zmax[:, 0] + np.log(np.mean(e, axis=1))  # log mean exp, stable
    w = e / e.sum(axis=1, keepdims=True)
    kl = float(np.mean(np.sum(w * z, axis=1) - lme))
    g = eta * kl_bound + lam * qc_limit + eta * float(np.mean(lme))
    grad = np.array([kl_bound - kl, qc_limit - float(np.mean(np.sum(w * qc, axis=1)))])
    return g, grad


def e_step(
    q_r: torch.Tensor,
    q_c: torch.Tensor,
    kl_bound: float,
    qc_limit: float,
    eta0: float = 1.0,
    lam0: float = 0.0,
    bounds: tuple[tuple[float, float], tuple[float, float]] = ((1e-6, 1e4), (0.0, 1e4)),
) -> EStep:
    """The E-step's ``q`` over the samples: ``q_r``, ``q_c`` are ``(B, K)`` values of ``K`` actions
    drawn from the old policy at each of ``B`` states."""
    from scipy.optimize import minimize

    if q_r.shape != q_c.shape or q_r.dim() != 2:
        raise ValueError(
            f"e_step: q_r and q_c must both be (B, K), got {tuple(q_r.shape)} and {tuple(q_c.shape)}"
        )
    if not kl_bound > 0:
        raise ValueError(f"e_step: kl_bound must be > 0, got {kl_bound}")
    qr = q_r.detach().double().cpu().numpy()
    qc = q_c.detach().double().cpu().numpy()
    x0 = np.array([min(max(eta0, bounds[0][0]), bounds[0][1]), min(max(lam0, bounds[1][0]), bounds[1][1])])
    res = minimize(
        _dual,
        x0,
        args=(qr, qc, kl_bound, qc_limit),
        jac=True,
        method="L-BFGS-B",
        bounds=bounds,
        options={"ftol": 1e-12, "gtol": 1e-9, "maxiter": 500},
    )
    eta, lam = float(res.x[0]), float(res.x[1])
    # the cost limit cannot be met inside the KL ball (lam grows, eta stops at its box's edge) or
    # the solver stopped short: keep lam and raise eta onto the ball, so the bound holds
    eta = _eta_on_the_bound(
        lambda e: kl_bound - _dual(np.array([e, lam]), qr, qc, kl_bound, qc_limit)[1][0], eta, kl_bound
    )
    z = (q_r.detach().double() - lam * q_c.detach().double()) / eta
    w = torch.softmax(z, dim=1)
    k = q_r.shape[1]
    kl = float(torch.sum(w * torch.log(torch.clamp(w * k, min=1e-300)), dim=1).mean())
    expected_qc = float(torch.sum(w * q_c.detach().double(), dim=1).mean())
    return EStep(w.to(q_r.dtype), eta, lam, kl, expected_qc, float(res.fun))


def _eta_on_the_bound(kl: Callable[[float], float], eta: float, kl_bound: float) -> float:
    """``eta`` itself if ``kl(eta) <= kl_bound``, else the larger ``eta`` whose KL is just inside the
    bound (bisection in ``log eta``; the KL falls monotonically to 0 as ``eta`` grows, past the
    solver's box if need be)."""
    if kl(eta) <= kl_bound:
        return eta
    lo, hi = eta, eta
    for _ in range(200):
        if kl(hi) <= kl_bound:
            break
        lo, hi = hi, hi * 4.0
    for _ in range(60):
        mid = float(np.sqrt(lo * hi))
        lo, hi = (mid, hi) if kl(mid) > kl_bound else (lo, mid)
    return hi


def decoupled_kls(
    mu_old: torch.Tensor, std_old: torch.Tensor, mu: torch.Tensor, std: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(KL_mu, KL_sigma)`` of diagonal Gaussians ``(B, A)``, each the batch mean of the sum over
    action dimensions: ``KL(N(mu_o, s_o) || N(mu, s_o))`` and ``KL(N(mu_o, s_o) || N(mu_o, s))``."""
    kl_mu = 0.5 * torch.sum((mu - mu_old) ** 2 / std_old**2, dim=-1).mean()
    ratio = std_old**2 / std**2
    kl_sigma = 0.5 * torch.sum(ratio - 1.0 - torch.log(ratio), dim=-1).mean()
    return kl_mu, kl_sigma


def _log_normal(u: torch.Tensor, mu: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """``log N(u; mu, std)`` summed over the last (action) dimension; ``u`` is ``(B, K, A)``."""
    z = (u - mu[:, None]) / std[:, None]
    return torch.sum(-0.5 * z**2 - torch.log(std[:, None]) - 0.5 * math.log(2 * math.pi), dim=-1)


def m_step_loss(
    u: torch.Tensor,
    weights: torch.Tensor,
    mu: torch.Tensor,
    std: torch.Tensor,
    mu_old: torch.Tensor,
    std_old: torch.Tensor,
    alpha_mu: float,
    alpha_sigma: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The M-step's loss for ``pi_theta = N(mu, std)`` (``(B, A)``, with gradients) fitting the
    E-step ``weights`` ``(B, K)`` on the pre-squash samples ``u`` ``(B, K, A)``; returns ``(loss,
    KL_mu, KL_sigma)``."""
    mu_old, std_old, w = mu_old.detach(), std_old.detach(), weights.detach()
    fit = torch.sum(w * (_log_normal(u, mu, std_old) + _log_normal(u, mu_old, std)), dim=1).mean()
    kl_mu, kl_sigma = decoupled_kls(mu_old, std_old, mu, std)
    return -fit + alpha_mu * kl_mu + alpha_sigma * kl_sigma, kl_mu, kl_sigma


def dual_step(alpha: float, kl: float, bound: float, lr: float, max_value: float = 1e4) -> float:
    """One step of a trust region's multiplier: up while ``kl > bound``, down otherwise, in ``[0, max]``."""
    return min(max(alpha + lr * (kl - bound), 0.0), max_value)


def qc_limit_from_episode_cost(cost_limit: float, gamma: float, episode_steps: int) -> float:
    """The cost-value limit that an episode cost limit means when the cost is spread evenly over
    ``episode_steps`` steps (FSRL's conversion): ``cost_limit / T * (1 - gamma^T) / (1 - gamma)``."""
    t = max(int(episode_steps), 1)
    return cost_limit / t * (1.0 - gamma**t) / (1.0 - gamma)
