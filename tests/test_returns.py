"""Vectorised returns against plain Python loops (CleanRL's GAE test, torchrl's TD(lambda) tests)."""

import pytest
import torch

from wmrmoe_ray.core.returns import discount_weights, discounted_sum, lambda_return


def _random(shape, seed):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(shape, generator=g, dtype=torch.float64)
    v = torch.randn(shape, generator=g, dtype=torch.float64)
    # continuation: mostly 1, some hard terminations, some soft (predicted) probabilities
    u = torch.rand(shape, generator=g, dtype=torch.float64)
    cont = torch.where(u < 0.15, 0.0, torch.where(u < 0.3, u, 1.0))
    return x, v, cont


def _lambda_return_loop(r, v, c, gamma, lam):
    h = len(r)
    out = [0.0] * h
    nxt = v[h - 1]
    for k in reversed(range(h)):
        out[k] = r[k] + gamma * c[k] * nxt
        if k > 0:
            nxt = (1 - lam) * v[k - 1] + lam * out[k]
    return out


def _discounted_loop(x, c, gamma):
    total, alive, disc = 0.0, 1.0, 1.0
    for k in range(len(x)):
        total += disc * alive * x[k]
        alive *= c[k]
        disc *= gamma
    return total


@pytest.mark.parametrize(("gamma", "lam"), [(0.99, 0.95), (0.9, 0.0), (0.97, 1.0), (1.0, 0.5)])
def test_lambda_return_matches_reference_loop(gamma, lam):
    r, v, c = _random((3, 5, 15), seed=1)
    got = lambda_return(r, v, c, gamma, lam)
    assert got.shape == r.shape
    for i in range(3):
        for j in range(5):
            ref = _lambda_return_loop(r[i, j].tolist(), v[i, j].tolist(), c[i, j].tolist(), gamma, lam)
            torch.testing.assert_close(got[i, j], torch.tensor(ref, dtype=torch.float64))


def test_lambda_return_special_cases():
    r, v, c = _random((4, 10), seed=2)
    gamma = 0.9
    one_step = lambda_return(r, v, c, gamma, 0.0)
    torch.testing.assert_close(one_step, r + gamma * c * v)
    # lam = 1: discounted sum of rewards truncated by termination, bootstrapped by v(s_H) once
    mc = lambda_return(r, v, c, gamma, 1.0)[:, 0]
    w = discount_weights(c, gamma)
    boot = w[:, -1] * gamma * c[:, -1] * v[:, -1]
    torch.testing.assert_close(mc, discounted_sum(r, c, gamma) + boot)


def test_lambda_return_stops_at_termination():
    r = torch.ones(1, 6, dtype=torch.float64)
    v = torch.full((1, 6), 100.0, dtype=torch.float64)
    c = torch.tensor([[1.0, 1.0, 0.0, 1.0, 1.0, 1.0]], dtype=torch.float64)
    ret = lambda_return(r, v, c, 0.5, 0.8)
    # terminal transition at k = 2: R_2 = r_2 exactly, and R_0 is independent of anything after it
    assert ret[0, 2].item() == 1.0
    v2 = v.clone()
    v2[:, 2:] = -5.0
    r2 = r.clone()
    r2[:, 3:] = 7.0
    torch.testing.assert_close(lambda_return(r2, v2, c, 0.5, 0.8)[:, :3], ret[:, :3])


@pytest.mark.parametrize("gamma", [1.0, 0.95, 0.5])
def test_discounted_sum_matches_reference_loop(gamma):
    x, _, c = _random((6, 4, 15), seed=3)
    got = discounted_sum(x, c, gamma)
    assert got.shape == (6, 4)
    for i in range(6):
        for j in range(4):
            ref = _discounted_loop(x[i, j].tolist(), c[i, j].tolist(), gamma)
            assert got[i, j].item() == pytest.approx(ref, rel=1e-12, abs=1e-12)


def test_discounted_cost_counts_the_terminal_penalty_and_nothing_after():
    cost = torch.tensor([0.1, 0.2, 5.0, 9.0, 9.0])
    cont = torch.tensor([1.0, 1.0, 0.0, 1.0, 1.0])
    g = 0.9
    assert discounted_sum(cost, cont, g).item() == pytest.approx(0.1 + 0.9 * 0.2 + 0.81 * 5.0)
