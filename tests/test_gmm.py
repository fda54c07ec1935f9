"""EM against scikit-learn, the KL entropy estimate against Monte Carlo (STYLE: tests that check numbers)."""

import math
import warnings

import numpy as np
import pytest
import torch
from sklearn.exceptions import ConvergenceWarning
from sklearn.mixture import GaussianMixture

from wmrmoe_ray.core.gmm import (
    GMM,
    entropy_kl,
    fit_em,
    gaussian_entropy,
    init_kmeanspp,
    log_prob,
    mixing_entropy,
    sample,
)


def _data(seed: int, n_per: int = 120, dim: int = 4) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centres = rng.normal(0.0, 3.0, size=(3, dim))
    scales = rng.uniform(0.3, 1.2, size=(3, dim))
    parts = [
        c + s * rng.standard_normal((n_per * (i + 1), dim))
        for i, (c, s) in enumerate(zip(centres, scales, strict=True))
    ]
    return np.concatenate(parts)


def _sklearn_em(x: np.ndarray, init: GMM, b: int, iters: int) -> GaussianMixture:
    w = init.weights[b].double().numpy()
    gm = GaussianMixture(
        n_components=init.n_components,
        covariance_type="diag",
        reg_covar=0.0,
        tol=0.0,
        max_iter=iters,
        n_init=1,
        weights_init=w / w.sum(),
        means_init=init.means[b].double().numpy(),
        precisions_init=(1.0 / init.variances[b]).double().numpy(),
        random_state=0,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        gm.fit(x)
    return gm


@pytest.mark.parametrize("iters", [1, 5, 30])
def test_em_matches_sklearn_diag_gaussian_mixture(iters):
    # two data sets in one batch, same init for both implementations
    xs = [_data(0), _data(1)[: len(_data(0))]]
    x = torch.tensor(np.stack(xs), dtype=torch.float64)
    init = init_kmeanspp(x, 3, generator=torch.Generator().manual_seed(0), var_floor=1e-12)
    ours, _ = fit_em(x, init, iters=iters, var_floor=1e-12)
    for b in range(2):
        ref = _sklearn_em(xs[b], init, b, iters)
        # float64 on both sides: the only differences are summation order (and our centred
        # variance formula vs sklearn's E[x^2] - mu^2), i.e. round-off
        np.testing.assert_allclose(ours.weights[b].numpy(), ref.weights_, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(ours.means[b].numpy(), ref.means_, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(ours.variances[b].numpy(), ref.covariances_, rtol=1e-8, atol=1e-10)


def test_weighted_em_equals_sklearn_on_replicated_points():
    x_np = _data(2, n_per=60)
    counts = np.random.default_rng(3).integers(1, 4, size=len(x_np))
    x = torch.tensor(x_np, dtype=torch.float64)[None]
    w = torch.tensor(counts, dtype=torch.float64)[None]
    init = init_kmeanspp(x, 3, generator=torch.Generator().manual_seed(1), sample_weight=w, var_floor=1e-12)
    ours, _ = fit_em(x, init, iters=10, sample_weight=w, var_floor=1e-12)
    ref = _sklearn_em(np.repeat(x_np, counts, axis=0), init, 0, 10)
    np.testing.assert_allclose(ours.weights[0].numpy(), ref.weights_, rtol=1e-9)
    np.testing.assert_allclose(ours.means[0].numpy(), ref.means_, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(ours.variances[0].numpy(), ref.covariances_, rtol=1e-8)


def test_float32_em_close_to_sklearn():
    x_np = _data(4)
    x = torch.tensor(x_np, dtype=torch.float32)[None]
    init = init_kmeanspp(x, 3, generator=torch.Generator().manual_seed(2), var_floor=1e-8)
    ours, _ = fit_em(x, init, iters=10, var_floor=1e-8)
    ref = _sklearn_em(x_np, init, 0, 10)
    np.testing.assert_allclose(ours.means[0].numpy(), ref.means_, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(ours.variances[0].numpy(), ref.covariances_, rtol=1e-3, atol=1e-5)


def test_log_prob_matches_sklearn_score_samples():
    x_np = _data(5)
    x = torch.tensor(x_np, dtype=torch.float64)[None]
    init = init_kmeanspp(x, 3, generator=torch.Generator().manual_seed(3))
    gmm, _ = fit_em(x, init, iters=3)
    ref = _sklearn_em(x_np, init, 0, 3)
    np.testing.assert_allclose(log_prob(gmm, x)[0].numpy(), ref.score_samples(x_np), rtol=1e-9, atol=1e-9)


def test_variance_floor_and_min_mass():
    x = torch.zeros(1, 10, 3, dtype=torch.float64)  # all points identical: zero variance
    init = GMM(
        torch.tensor([[0.5, 0.5]], dtype=torch.float64),
        torch.tensor([[[0.0, 0.0, 0.0], [50.0, 50.0, 50.0]]], dtype=torch.float64),
        torch.ones(1, 2, 3, dtype=torch.float64),
    )
    gmm, resp = fit_em(x, init, iters=2, var_floor=0.01, min_mass=1e-6)
    assert torch.all(gmm.variances[0, 0] == 0.01)
    # the far component gets no points: it keeps its mean instead of collapsing to 0
    assert torch.allclose(gmm.means[0, 1], init.means[0, 1])
    assert gmm.weights[0, 1] < 1e-6
    assert torch.allclose(resp.sum(-1), torch.ones(1, 10, dtype=torch.float64))


def test_init_and_sampling_are_deterministic_under_a_generator():
    x = torch.tensor(_data(6), dtype=torch.float32)[None].repeat(2, 1, 1)
    a = init_kmeanspp(x, 4, generator=torch.Generator().manual_seed(7))
    b = init_kmeanspp(x, 4, generator=torch.Generator().manual_seed(7))
    c = init_kmeanspp(x, 4, generator=torch.Generator().manual_seed(8))
    assert all(torch.equal(p, q) for p, q in zip(a, b, strict=True))
    assert not torch.equal(a.means, c.means)
    s1, k1 = sample(a, 50, torch.Generator().manual_seed(1))
    s2, k2 = sample(a, 50, torch.Generator().manual_seed(1))
    assert torch.equal(s1, s2) and torch.equal(k1, k2)


def test_samples_follow_the_mixture():
    gmm = GMM(
        torch.tensor([[0.7, 0.3]]),
        torch.tensor([[[-2.0, 1.0], [3.0, 0.0]]]),
        torch.tensor([[[0.25, 1.0], [4.0, 0.01]]]),
    )
    x, comp = sample(gmm, 200_000, torch.Generator().manual_seed(0))
    share = (comp == 0).float().mean()
    assert abs(share - 0.7) < 0.005  # 5 sigma of a binomial share at n = 2e5
    for m in range(2):
        xm = x[0][comp[0] == m]
        assert torch.allclose(xm.mean(0), gmm.means[0, m], atol=0.05)
        assert torch.allclose(xm.var(0), gmm.variances[0, m], rtol=0.03)


def _mc_entropy(gmm: GMM, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Monte-Carlo ``-E[log q(x)]`` and its standard error, per batch entry."""
    x, _ = sample(gmm, n, torch.Generator().manual_seed(seed))
    lp = log_prob(gmm, x)
    return -lp.mean(1), lp.std(1) / math.sqrt(n)


def test_entropy_of_a_single_gaussian_is_exact():
    var = torch.tensor([[[0.04, 0.25, 1.0, 2.0, 0.01, 0.5]]], dtype=torch.float64)
    one = GMM(torch.ones(1, 1, dtype=torch.float64), torch.randn(1, 1, 6, dtype=torch.float64), var)
    exact = 0.5 * (6 * math.log(2 * math.pi * math.e) + var.log().sum())
    assert torch.allclose(entropy_kl(one), exact[None])
    assert float(mixing_entropy(one)) == 0.0
    # M identical components are still one Gaussian: all KLs are 0, the mixing term vanishes
    three = GMM(
        torch.tensor([[0.2, 0.3, 0.5]], dtype=torch.float64), one.means.repeat(1, 3, 1), var.repeat(1, 3, 1)
    )
    assert torch.allclose(entropy_kl(three), exact[None])
    mc, se = _mc_entropy(three, 100_000, 0)
    assert abs(float(mc - exact)) < 4 * float(se)


def test_entropy_of_well_separated_components_matches_monte_carlo():
    # 3 components 40+ standard deviations apart: the overlap terms exp(-KL) are ~e^-800, so the
    # estimate equals sum_m pi_m H[N_m] + H(pi), which is the true entropy; any difference from
    # the Monte-Carlo estimate is sampling error, so the tolerance is 4 standard errors of it
    # (n = 200 000, SE about 0.004 nats).
    torch.manual_seed(0)
    D = 6
    means = torch.tensor([0.0, 40.0, -40.0], dtype=torch.float64)[:, None].repeat(1, D)
    var = torch.rand(3, D, dtype=torch.float64) * 0.9 + 0.1
    pi = torch.tensor([0.5, 0.3, 0.2], dtype=torch.float64)
    gmm = GMM(pi[None], means[None], var[None])
    est = entropy_kl(gmm)
    closed = (pi * gaussian_entropy(var)).sum() - (pi * pi.log()).sum()
    assert torch.allclose(est, closed[None], atol=1e-9)
    assert torch.allclose(mixing_entropy(gmm), -(pi * pi.log()).sum()[None], atol=1e-9)
    mc, se = _mc_entropy(gmm, 200_000, 1)
    assert float(se) < 0.01
    assert abs(float(est - mc)) < 4 * float(se), (float(est), float(mc), float(se))


def test_entropy_estimate_brackets_overlapping_mixtures():
    # Overlapping components: the KL estimate is only an upper bound (Kolchinsky-Tracey), and the
    # true entropy is at least sum_m pi_m H[N_m] (concavity); check both against Monte Carlo,
    # allowing 4 standard errors, and that the bound is not vacuous (within H(pi) of the lower one).
    pi = torch.tensor([[0.4, 0.6]], dtype=torch.float64)
    means = torch.tensor([[[0.0, 0.0], [1.0, 0.5]]], dtype=torch.float64)
    var = torch.tensor([[[1.0, 0.5], [0.7, 1.2]]], dtype=torch.float64)
    gmm = GMM(pi, means, var)
    mc, se = _mc_entropy(gmm, 200_000, 2)
    lower = (pi * gaussian_entropy(var)).sum(-1)
    est = entropy_kl(gmm)
    assert float(mc) <= float(est) + 4 * float(se)
    assert float(mc) >= float(lower) - 4 * float(se)
    assert float(est - lower) < float(-(pi * pi.log()).sum())


def test_inputs_are_not_modified():
    x = torch.tensor(_data(7), dtype=torch.float32)[None]
    x0 = x.clone()
    init = init_kmeanspp(x, 3, generator=torch.Generator().manual_seed(0))
    init0 = [t.clone() for t in init]
    fit_em(x, init, iters=3)
    assert torch.equal(x, x0)
    assert all(torch.equal(a, b) for a, b in zip(init, init0, strict=True))
