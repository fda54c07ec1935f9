"""Returns over (imagined or planned) trajectories, vectorised over any leading batch shape.

Time is the **last** dimension, length ``H``. Index ``k`` holds the quantities of the transition
``s_k -> s_{k+1}``: ``x[..., k]`` is the reward (or cost) received on arriving at ``s_{k+1}``,
``cont[..., k]`` the probability that the episode continues after ``s_{k+1}`` (0 if ``s_{k+1}`` is
terminal) and ``value[..., k] = v(s_{k+1})``.
"""

from __future__ import annotations

import torch


def discounted_sum(x: torch.Tensor, cont: torch.Tensor, gamma: float) -> torch.Tensor:
    """``sum_k gamma^k (prod_{j<k} cont_j) x_k`` over the last dim (truncated by termination).

    The terminal transition's own reward/cost (e.g. the collision penalty) is counted; nothing
    after it is. ``(..., H) -> (...)``.
    """
    return (discount_weights(cont, gamma) * x).sum(-1)


def discount_weights(cont: torch.Tensor, gamma: float) -> torch.Tensor:
    """``w_k = gamma^k prod_{j<k} cont_j`` (``w_0 = 1``), ``(..., H)``."""
    h = cont.shape[-1]
    alive = torch.cumprod(torch.cat([torch.ones_like(cont[..., :1]), cont[..., :-1]], -1), -1)
    powers = gamma ** torch.arange(h, device=cont.device, dtype=cont.dtype)
    return alive * powers


def lambda_return(
    reward: torch.Tensor, value: torch.Tensor, cont: torch.Tensor, gamma: float, lam: float
) -> torch.Tensor:
    """TD(lambda) returns ``R_k`` for ``k = 0 .. H-1``, ``(..., H)`` each (Dreamer's form).

    ``R_k = r_k + gamma cont_k ((1 - lam) v(s_{k+1}) + lam R_{k+1})`` with ``R_{H-1}`` bootstrapped
    by ``v(s_H)``: ``R_{H-1} = r_{H-1} + gamma cont_{H-1} v(s_H)``. ``lam = 0`` gives one-step TD
    targets, ``lam = 1`` the discounted sum bootstrapped once at the horizon.
    """
    assert reward.shape == value.shape == cont.shape, (reward.shape, value.shape, cont.shape)
    h = reward.shape[-1]
    disc = gamma * cont
    # interpolation target of each step: (1 - lam) v_{k+1} + lam R_{k+1}; the last uses v_H alone
    out = []
    nxt = value[..., -1]
    for k in reversed(range(h)):
        ret = reward[..., k] + disc[..., k] * nxt
        out.append(ret)
        if k > 0:
            nxt = (1.0 - lam) * value[..., k - 1] + lam * ret
    return torch.stack(out[::-1], -1)
