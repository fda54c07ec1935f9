"""Diagonal-covariance Gaussian mixtures over flattened ``H x A`` action sequences, batched over B.

The planner's distribution (paper Sec. III-C, Stage IV) and the short-term memory expert's
proposal (Sec. III-B) are both a :class:`GMM`. Everything here is pure torch, works on any device
and dtype, and never modifies its inputs.

Shapes: B batch, N points, M components, D = H * A flattened sequence dims.

- :func:`fit_em`: (weighted) EM, the same updates as scikit-learn's
  ``GaussianMixture(covariance_type="diag")`` (``tests/test_gmm.py`` checks this), with a variance
  floor (and optional ceiling) in place of sklearn's additive ``reg_covar``.
- :func:`init_kmeanspp`: deterministic (under a ``torch.Generator``) k-means++ seeding.
- :func:`entropy_kl`: the KL-based approximation of the mixture entropy of eq. U_t (Kolchinsky and
  Tracey 2017). The paper prints only the mode-mixing part of that estimator,
  ``-sum_m pi_m ln sum_j pi_j exp(-KL(N_m || N_j))`` (:func:`mixing_entropy`), which is 0 for any
  single Gaussian whatever its spread; the estimator of the entropy ``H[q*]`` that eq. U_t
  approximates adds the components' own entropies ``sum_m pi_m H[N_m]``. It is exact for one
  Gaussian, tends to the exact entropy as components separate, and is an upper bound in between.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

_LOG_2PI = math.log(2.0 * math.pi)


class GMM(NamedTuple):
    """A batch of diagonal-covariance Gaussian mixtures."""

    weights: torch.Tensor  # (B, M) on the simplex
    means: torch.Tensor  # (B, M, D)
    variances: torch.Tensor  # (B, M, D) > 0

    @property
    def n_components(self) -> int:
        return self.means.shape[1]

    @property
    def dim(self) -> int:
        return self.means.shape[2]

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> GMM:
        return GMM(*(t.to(device=device, dtype=dtype) for t in self))

    def select(self, mask: torch.Tensor, other: GMM) -> GMM:
        """Per batch entry: ``self`` where ``mask`` (B,) is true, else ``other`` (same shapes)."""
        w = torch.where(mask[:, None], self.weights, other.weights)
        m = torch.where(mask[:, None, None], self.means, other.means)
        v = torch.where(mask[:, None, None], self.variances, other.variances)
        return GMM(w, m, v)


def _check(gmm: GMM) -> tuple[int, int, int]:
    B, M, D = gmm.means.shape
    assert gmm.weights.shape == (B, M), f"weights {tuple(gmm.weights.shape)} != {(B, M)}"
    assert gmm.variances.shape == (B, M, D), f"variances {tuple(gmm.variances.shape)} != {(B, M, D)}"
    return B, M, D


def component_log_prob(gmm: GMM, x: torch.Tensor) -> torch.Tensor:
    """``log N(x_n | mu_m, diag var_m)``: x (B, N, D) -> (B, N, M)."""
    B, _M, D = _check(gmm)
    assert x.dim() == 3 and x.shape[0] == B and x.shape[2] == D, f"x {tuple(x.shape)} vs GMM {B}x{D}"
    diff = x[:, :, None, :] - gmm.means[:, None, :, :]  # (B, N, M, D)
    maha = (diff * diff / gmm.variances[:, None]).sum(-1)
    log_det = gmm.variances.log().sum(-1)  # (B, M)
    return -0.5 * (maha + log_det[:, None, :] + D * _LOG_2PI)


def responsibilities(gmm: GMM, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """E-step: posterior ``r_nm`` (B, N, M) and the mixture's log-density ``log q(x_n)`` (B, N)."""
    joint = component_log_prob(gmm, x) + gmm.weights.clamp_min(1e-38).log()[:, None, :]
    log_px = torch.logsumexp(joint, dim=-1)
    return (joint - log_px[..., None]).exp(), log_px


def log_prob(gmm: GMM, x: torch.Tensor) -> torch.Tensor:
    """``log q(x_n)`` of the mixture: x (B, N, D) -> (B, N)."""
    return responsibilities(gmm, x)[1]


def standard_normal(shape: tuple[int, ...], generator: torch.Generator, like: torch.Tensor) -> torch.Tensor:
    """Standard normals drawn on the generator's device, returned on ``like``'s device and dtype."""
    z = torch.randn(shape, generator=generator, device=generator.device, dtype=like.dtype)
    return z.to(like.device)


def sample(gmm: GMM, n: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` draws per batch entry: ``(x (B, n, D), component index (B, n) long)``."""
    B, _M, D = _check(gmm)
    comp = torch.multinomial(gmm.weights.to(generator.device), n, replacement=True, generator=generator)
    comp = comp.to(gmm.means.device)
    z = standard_normal((B, n, D), generator, gmm.means)
    return sample_components(gmm, comp, z), comp


def sample_components(gmm: GMM, comp: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """``mu_c + sigma_c * z`` for given components ``comp`` (B, n) and standard normals z (B, n, D)."""
    B, _M, D = _check(gmm)
    idx = comp[..., None].expand(B, comp.shape[1], D)
    mu = torch.gather(gmm.means, 1, idx)
    std = torch.gather(gmm.variances, 1, idx).sqrt()
    return mu + std * z


def fit_em(
    x: torch.Tensor,
    init: GMM,
    *,
    iters: int,
    sample_weight: torch.Tensor | None = None,
    var_floor: float = 1e-6,
    var_ceil: float | None = None,
    min_mass: float = 0.0,
) -> tuple[GMM, torch.Tensor]:
    """``iters`` EM iterations from ``init`` on points x (B, N, D); returns the GMM and the last E-step.

    M-step with weights ``w_n`` (a point of weight 2 counts as two copies, so integer weights equal
    replication): ``N_m = sum_n w_n r_nm + 10 eps``, ``pi_m = N_m / sum N``,
    ``mu_m = sum_n w_n r_nm x_n / N_m``, ``var_m = clamp(sum_n w_n r_nm (x_n - mu_m)^2 / N_m,
    var_floor, var_ceil)``; sklearn adds ``reg_covar`` instead of clamping and uses the same
    ``10 eps`` (so with variances above the floor the two agree). A component whose mass
    ``N_m / sum N`` falls to ``min_mass`` or below keeps its previous mean and variance (its weight
    is still updated), so it cannot collapse onto the origin; ``min_mass = 0`` is sklearn's behaviour.
    The returned responsibilities (B, N, M) are those of the last E-step, the ones the final
    parameters were computed from.
    """
    B, M, D = _check(init)
    assert x.shape[0] == B and x.shape[2] == D, f"x {tuple(x.shape)} vs GMM {B}x{M}x{D}"
    if iters < 1:
        raise ValueError(f"fit_em needs iters >= 1, got {iters}")
    w = torch.ones(x.shape[:2], dtype=x.dtype, device=x.device) if sample_weight is None else sample_weight
    assert w.shape == x.shape[:2], f"sample_weight {tuple(w.shape)} != {tuple(x.shape[:2])}"
    eps = 10 * torch.finfo(x.dtype).eps
    gmm = init
    resp = x.new_zeros(B, x.shape[1], M)
    for _ in range(iters):
        resp, _ = responsibilities(gmm, x)
        rw = resp * w[..., None]  # (B, N, M)
        nk = rw.sum(1) + eps  # (B, M)
        means = torch.einsum("bnm,bnd->bmd", rw, x) / nk[..., None]
        diff = x[:, :, None, :] - means[:, None, :, :]
        var = torch.einsum("bnm,bnmd->bmd", rw, diff * diff) / nk[..., None]
        var = var.clamp(min=var_floor, max=var_ceil)
        weights = nk / nk.sum(-1, keepdim=True)
        if min_mass > 0:
            keep = (weights <= min_mass)[..., None]
            means = torch.where(keep, gmm.means, means)
            var = torch.where(keep, gmm.variances, var)
        gmm = GMM(weights, means, var)
    return gmm, resp


def init_kmeanspp(
    x: torch.Tensor,
    n_components: int,
    *,
    generator: torch.Generator,
    sample_weight: torch.Tensor | None = None,
    var_floor: float = 1e-6,
    var_ceil: float | None = None,
) -> GMM:
    """k-means++ seeding: means = M points drawn with probability ``w_n * d^2(x_n, chosen)``.

    Variances are the weighted data variance (floored, capped) for every component; weights are
    uniform. Deterministic under ``generator``. With fewer distinct points than components the
    remaining means repeat chosen points (the tiny probability floor keeps the draw valid).
    """
    B, N, D = x.shape
    w = torch.ones(B, N, dtype=x.dtype, device=x.device) if sample_weight is None else sample_weight
    w = w / w.sum(-1, keepdim=True)
    rows = torch.arange(B, device=x.device)
    first = torch.multinomial(w.to(generator.device), 1, generator=generator).squeeze(1).to(x.device)
    chosen = [x[rows, first]]  # each (B, D)
    d2 = ((x - chosen[0][:, None]) ** 2).sum(-1)
    for _ in range(1, n_components):
        p = w * d2 + 1e-12 * w
        nxt = torch.multinomial(p.to(generator.device), 1, generator=generator).squeeze(1).to(x.device)
        chosen.append(x[rows, nxt])
        d2 = torch.minimum(d2, ((x - chosen[-1][:, None]) ** 2).sum(-1))
    means = torch.stack(chosen, dim=1)
    mu = (w[..., None] * x).sum(1, keepdim=True)
    var = (w[..., None] * (x - mu) ** 2).sum(1).clamp(min=var_floor, max=var_ceil)
    weights = torch.full((B, n_components), 1.0 / n_components, dtype=x.dtype, device=x.device)
    return GMM(weights, means, var[:, None, :].expand(B, n_components, D).clone())


def kl_diag(gmm: GMM) -> torch.Tensor:
    """Pairwise ``KL(N_m || N_j)`` (B, M, M) between the components of each mixture."""
    _check(gmm)
    mu_m, mu_j = gmm.means[:, :, None], gmm.means[:, None, :]
    v_m, v_j = gmm.variances[:, :, None], gmm.variances[:, None, :]
    kl = 0.5 * ((v_j / v_m).log() + (v_m + (mu_m - mu_j) ** 2) / v_j - 1.0)
    return kl.sum(-1)


def gaussian_entropy(variances: torch.Tensor) -> torch.Tensor:
    """Differential entropy [nats] of diagonal Gaussians: (..., D) variances -> (...)."""
    D = variances.shape[-1]
    return 0.5 * (D * (1.0 + _LOG_2PI) + variances.log().sum(-1))


def mixing_entropy(gmm: GMM) -> torch.Tensor:
    """The right-hand side of eq. U_t as printed: ``-sum_m pi_m ln sum_j pi_j e^{-KL(N_m||N_j)}`` (B,).

    Between 0 (all components equal) and ``H(pi)`` (fully separated components).
    """
    log_pi = gmm.weights.clamp_min(1e-38).log()
    inner = torch.logsumexp(log_pi[:, None, :] - kl_diag(gmm), dim=-1)  # (B, M)
    return -(gmm.weights * inner).sum(-1)


def entropy_kl(gmm: GMM) -> torch.Tensor:
    """KL-based estimate of the mixture entropy ``H[q*]`` (eq. U_t) in nats (B,).

    ``H_KL = sum_m pi_m H[N_m] - sum_m pi_m ln sum_j pi_j exp(-KL(N_m || N_j))`` (Kolchinsky and
    Tracey 2017, eq. 10 with the KL divergence): exact for a single Gaussian and for fully
    separated components, an upper bound on the true entropy otherwise.
    """
    return (gmm.weights * gaussian_entropy(gmm.variances)).sum(-1) + mixing_entropy(gmm)
