"""Small building blocks of the world model and the long-term expert (DreamerV3 recipe).

- ``symlog(x) = sign(x) ln(1 + |x|)`` and its inverse ``symexp``: targets and inputs of widely
  varying magnitude (DreamerV3 eq. 9);
- :class:`MLP`: Linear -> LayerNorm -> SiLU blocks and a linear output layer;
- :class:`TwoHot`: discrete regression on a symlog grid (DreamerV3 "symexp twohot"), used for the
  reward and cost heads, where the collision / road departure spikes of 5.0 make a plain
  regression average the rare spike into its neighbours;
- categorical helpers: unimix (1 % uniform mixture), straight-through one-hot samples drawn with an
  explicit ``torch.Generator``, and the KL between factorised categoricals.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


def symlog(x: torch.Tensor) -> torch.Tensor:
    return torch.sign(x) * torch.log1p(x.abs())


def symexp(x: torch.Tensor) -> torch.Tensor:
    return torch.sign(x) * torch.expm1(x.abs())


class MLP(nn.Module):
    """``layers`` x (Linear -> LayerNorm -> SiLU) then Linear to ``out_dim``.

    ``out_scale`` multiplies the default init of the output layer; DreamerV3 zero-initialises its
    reward head and critics, we use a small non-zero scale so that every parameter receives a
    gradient from the first update (a zero output layer blocks the gradient to the layers below).
    """

    def __init__(self, in_dim: int, out_dim: int, hidden: int, layers: int, out_scale: float = 1.0) -> None:
        super().__init__()
        blocks: list[nn.Module] = []
        dim = in_dim
        for _ in range(layers):
            blocks += [nn.Linear(dim, hidden), nn.LayerNorm(hidden), nn.SiLU()]
            dim = hidden
        self.body = nn.Sequential(*blocks)
        self.out = nn.Linear(dim, out_dim)
        if out_scale != 1.0:
            with torch.no_grad():
                self.out.weight.mul_(out_scale)
                self.out.bias.zero_()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(self.body(x))


class TwoHot(nn.Module):
    """Discrete regression over ``bins`` points equally spaced in ``symlog(y / scale)``.

    The grid spans ``[-L, L]`` (``[0, L]`` with ``nonneg``), ``L = symlog(max_value / scale)``.
    ``scale`` sets the resolution near zero: bins are about ``scale * step`` apart there and a
    constant *relative* distance apart above ``scale``, so small risk-field costs (1e-4 .. 1e-2) are
    ranked as well as the collision spikes (5.0). DreamerV3's symexp two-hot is ``scale = 1``.

    ``loss(logits, y)``: cross-entropy against the two-hot encoding of ``symlog(y / scale)``;
    ``mean(logits)``: ``sum_i p_i scale symexp(b_i)``, the expectation in the target's own units.
    (DreamerV3 takes ``symexp(sum_i p_i b_i)``, which shrinks a 10 % chance of a 5.0 cost toward the
    likely small value; a planner that bounds expected cost needs the plain expectation.)
    """

    def __init__(self, bins: int, max_value: float, scale: float = 1.0, nonneg: bool = False) -> None:
        super().__init__()
        if bins < 3:
            raise ValueError(f"two-hot regression needs at least 3 bins, got {bins}")
        limit = float(symlog(torch.tensor(max_value / scale)))
        grid = torch.linspace(0.0 if nonneg else -limit, limit, bins)
        self.scale = float(scale)
        self.register_buffer("grid", grid, persistent=False)
        self.register_buffer("values", scale * symexp(grid), persistent=False)
        self.grid: torch.Tensor
        self.values: torch.Tensor

    @property
    def bins(self) -> int:
        return int(self.grid.numel())

    def mean(self, logits: torch.Tensor, log_prior_shift: torch.Tensor | None = None) -> torch.Tensor:
        """Expectation in the target's units; ``log_prior_shift (bins,)`` is subtracted from the
        logits first (undoes a loss weight that depended on the target, see ``RSSMWorldModel``)."""
        if log_prior_shift is not None:
            logits = logits - log_prior_shift
        return torch.softmax(logits, dim=-1) @ self.values

    def encode(self, y: torch.Tensor) -> torch.Tensor:
        """``(...,)`` targets -> ``(..., bins)`` two-hot weights on the grid."""
        x = symlog(y / self.scale).clamp(self.grid[0], self.grid[-1])
        n = self.bins
        step = self.grid[1] - self.grid[0]
        pos = (x - self.grid[0]) / step
        lo = pos.floor().clamp(0, n - 2)
        w_hi = (pos - lo).clamp(0.0, 1.0)
        lo_i = lo.long()
        target = torch.zeros(*y.shape, n, dtype=y.dtype, device=y.device)
        target.scatter_(-1, lo_i[..., None], (1.0 - w_hi)[..., None])
        target.scatter_add_(-1, (lo_i + 1)[..., None], w_hi[..., None])
        return target

    def loss(self, logits: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """``(...,)`` cross-entropy per element."""
        return -(self.encode(y) * torch.log_softmax(logits, dim=-1)).sum(-1)


# -- factorised categorical latents ----------------------------------------------------------------
def unimix_logits(logits: torch.Tensor, unimix: float) -> torch.Tensor:
    """Log-probabilities of ``(1 - u) softmax(logits) + u / C`` (DreamerV3 unimix)."""
    if unimix <= 0:
        return torch.log_softmax(logits, dim=-1)
    probs = torch.softmax(logits, dim=-1)
    probs = (1.0 - unimix) * probs + unimix / logits.shape[-1]
    return torch.log(probs)


def sample_onehot(
    logits: torch.Tensor, generator: torch.Generator | None = None, straight_through: bool = True
) -> torch.Tensor:
    """One-hot sample ``(..., C)`` of a categorical given log-probabilities, by inverse CDF.

    With ``straight_through`` the result carries the gradient of the probabilities
    (``onehot + p - sg(p)``), as DreamerV3 does to backpropagate through sampled latents; with
    gradients disabled (planning) that identity is skipped.
    """
    probs = torch.softmax(logits, dim=-1)
    u = torch.rand((*probs.shape[:-1], 1), generator=generator, device=probs.device, dtype=probs.dtype)
    cdf = probs.detach().cumsum(-1)
    idx = (cdf < u).sum(-1).clamp(max=probs.shape[-1] - 1)
    onehot = F.one_hot(idx, probs.shape[-1]).to(probs.dtype)
    if straight_through and torch.is_grad_enabled():
        onehot = onehot + probs - probs.detach()
    return onehot


def mode_onehot(logits: torch.Tensor, straight_through: bool = True) -> torch.Tensor:
    probs = torch.softmax(logits, dim=-1)
    onehot = F.one_hot(probs.argmax(-1), probs.shape[-1]).to(probs.dtype)
    if straight_through and torch.is_grad_enabled():
        onehot = onehot + probs - probs.detach()
    return onehot


def categorical_kl(lhs_logits: torch.Tensor, rhs_logits: torch.Tensor) -> torch.Tensor:
    """``KL(lhs || rhs)`` of factorised categoricals ``(..., G, C)`` (log-probs), summed over G."""
    p = torch.softmax(lhs_logits, dim=-1)
    kl = (p * (torch.log_softmax(lhs_logits, -1) - torch.log_softmax(rhs_logits, -1))).sum(-1)
    return kl.sum(-1)
