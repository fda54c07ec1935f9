"""Risk-aware router ``w_t = g_psi(s_t, G_{t-1}, U_{t-1})`` and its distillation (paper III-B, III-E).

Router input (decisions where the paper is silent, docs/PLANNER.md):

- ``s_t``: the world model's features ``(B, F)`` of the current (posterior) state;
- ``G_{t-1}``: a fixed-size summary of the previous decision's final GMM
  (:func:`summarize_memory`, ``2 A + 3`` numbers, independent of ``M`` and ``H``): a validity flag;
  the mixture's mean and standard deviation of the action it planned for *now* (its step 1, the
  step the memory expert's shift turns into the first one); the weighted mean log standard
  deviation over the whole sequence; and the normalised entropy of the mixing weights
  ``H(pi) / ln M`` (0 for one component);
- ``U_{t-1}``: the previous decision's uncertainty per action dimension, ``U_{t-1} / (H A)``
  [nats], so that one router serves every horizon. Invalid (episode-start) memories give zeros.

Output: softmax over the enabled experts (ablations mask the others to exactly 0).

Candidate budget (:func:`split_budget`): the planner first mixes the router's weights with a
uniform floor over the enabled experts (``min_share``, so no expert can be starved of candidates
and never recover, since its elite share would then stay 0), then rounds ``N w`` by the largest
remainder method (Hamilton): floors first, the remaining candidates to the largest fractional
parts, ties to the lower expert index. Deterministic, sums to N exactly.

Distillation (eq. L_gate), per planning step ``t`` from the planner's trace:

- raw target ``y_raw`` = the experts' shares of the final elite set (eq. y_raw), traced;
- rectification (eq. target_rectification): ``y* = (1 - sigma(U_t)) y_raw + sigma(U_t) 1_rule`` with
  ``sigma(U) = logistic((U / (H A) - u_threshold) / u_temperature)``, a logistic in the per-dimension
  uncertainty that saturates to 1 above the threshold (0 when the rule expert is ablated);
- advantage ``A_t``: the planner traces ``A_raw = J(plan) - mean_n J(n)``, the value of the executed
  plan over the mean of the experts' first-iteration proposals, with ``J = R - lambda C`` (the
  discounted H-step return and cost, lambda the planner's explicit multiplier); the loss uses
  ``A_t = clip(max(A_raw, 0) / (mean_batch max(A_raw, 0) + 1e-8), adv_min, adv_max)``, i.e. steps where
  planning mattered more than on average weigh more, scale-free in reward units, and every step
  keeps at least ``adv_min`` (so the rectification is learned in low-stakes steps too);
- ``L_gate = loss_weight * mean_t [ -A_t sum_k y*_k log w_k - beta H(w_t) ]``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

from wmrmoe_ray.core.experts import EXPERT_NAMES, K_SAFE, N_EXPERTS, PlannerMemory
from wmrmoe_ray.core.layout import ACTION_DIM
from wmrmoe_ray.core.networks import MLP
from wmrmoe_ray.core.strict_config import ConfigError, check_range

_MASKED = -1e9  # logit of a disabled expert: softmax gives exactly 0, 0 * log w stays finite


@dataclass(frozen=True)
class RouterConfig:
    """Router network and its distillation loss (paper eq. L_gate)."""

    hidden: int = 64  # MLP width
    layers: int = 1  # hidden layers
    out_scale: float = 0.1  # init scale of the output layer: small, so w starts near uniform
    min_share: float = 0.05  # candidate-budget floor per enabled expert (fraction of N)
    entropy_bonus: float = 1e-2  # beta of eq. L_gate
    u_threshold: float = 0.0  # threshold of sigma(U) [nats per action dim] (0: about a 0.24 std spread)
    u_temperature: float = 0.1  # temperature of sigma(U) [nats per action dim]
    adv_min: float = 0.1  # floor of the normalised advantage A_t
    adv_max: float = 5.0  # cap of the normalised advantage A_t
    loss_weight: float = 1.0  # scale of L_gate
    lr: float = 3e-4  # Adam learning rate
    grad_clip: float = 100.0  # global gradient-norm clip

    def validate(self) -> None:
        check_range("router.hidden", self.hidden, 1)
        check_range("router.layers", self.layers, 0, 8)
        check_range("router.out_scale", self.out_scale, 0.0, lo_open=True)
        check_range("router.min_share", self.min_share, 0.0, 1.0 / N_EXPERTS)
        check_range("router.entropy_bonus", self.entropy_bonus, 0.0)
        check_range("router.u_temperature", self.u_temperature, 0.0, lo_open=True)
        check_range("router.adv_min", self.adv_min, 0.0)
        check_range("router.adv_max", self.adv_max, 0.0, lo_open=True)
        if self.adv_min > self.adv_max:
            raise ConfigError(
                f"router.adv_min={self.adv_min} exceeds router.adv_max={self.adv_max}; lower adv_min."
            )
        check_range("router.loss_weight", self.loss_weight, 0.0)
        check_range("router.lr", self.lr, 0.0, 1.0, lo_open=True)
        check_range("router.grad_clip", self.grad_clip, 0.0, lo_open=True)


def summary_dim(action_dim: int = ACTION_DIM) -> int:
    """Size of the ``G_{t-1}`` summary."""
    return 2 * action_dim + 3


def summarize_memory(
    memory: PlannerMemory | None,
    batch: int,
    action_dim: int = ACTION_DIM,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """``G_{t-1}`` summary (B, 2A + 3): [valid, mean (A), std (A), mean log std, H(pi) / ln M]."""
    out = torch.zeros(batch, summary_dim(action_dim), device=device, dtype=dtype)
    if memory is None:
        return out
    g = memory.gmm.to(device, dtype)
    B, M, _ = g.means.shape
    H, A = memory.horizon, memory.action_dim
    assert (batch, action_dim) == (B, A), (B, batch, A, action_dim)
    k = min(1, H - 1)
    mu = g.means.reshape(B, M, H, A)[:, :, k]
    var = g.variances.reshape(B, M, H, A)[:, :, k]
    pi = g.weights[..., None]
    mean = (pi * mu).sum(1)
    std = (pi * (var + (mu - mean[:, None]) ** 2)).sum(1).sqrt()
    log_std = (g.weights * (0.5 * g.variances.log()).mean(-1)).sum(-1)
    h_pi = -(g.weights * g.weights.clamp_min(1e-38).log()).sum(-1) / math.log(M) if M > 1 else log_std * 0
    feats = torch.cat(
        [torch.ones(B, 1, device=device, dtype=dtype), mean, std, log_std[:, None], h_pi[:, None]], -1
    )
    return torch.where(memory.valid.to(device)[:, None], feats, out)


def enabled_mask(
    use_rl: bool = True, use_memory: bool = True, use_rule: bool = True, device: torch.device | str = "cpu"
) -> torch.Tensor:
    """(K,) bool in expert order (RL, MEMORY, RULE)."""
    return torch.tensor([use_rl, use_memory, use_rule], dtype=torch.bool, device=device)


def masked_uniform(
    batch: int, enabled: torch.Tensor, dtype: torch.dtype = torch.float32, fixed: Sequence[float] = ()
) -> torch.Tensor:
    """Uniform weights over the enabled experts (the ``w/o Router`` ablation), (B, K); with
    ``fixed`` (one weight per expert) those weights instead, renormalised over the enabled ones."""
    w = enabled.to(dtype)
    if len(fixed):
        w = w * torch.as_tensor(list(fixed), dtype=dtype, device=enabled.device)
    w = w / w.sum()
    return w.expand(batch, -1).clone()


class Router(nn.Module):
    """``g_psi``: an MLP on ``[s_t, G_{t-1} summary, U_{t-1} per dim]`` -> softmax over K experts."""

    def __init__(self, feat_dim: int, action_dim: int = ACTION_DIM, cfg: RouterConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or RouterConfig()
        cfg.validate()
        self.feat_dim, self.action_dim = feat_dim, action_dim
        in_dim = feat_dim + summary_dim(action_dim) + 1
        self.net = MLP(in_dim, N_EXPERTS, cfg.hidden, cfg.layers, out_scale=cfg.out_scale)

    def log_weights(
        self,
        feat: torch.Tensor,
        g_summary: torch.Tensor,
        u_prev: torch.Tensor,
        enabled: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``log w_t`` (B, K); disabled experts get a finite -1e9 (their ``w`` is exactly 0)."""
        B = feat.shape[0]
        assert feat.shape == (B, self.feat_dim), f"feat {tuple(feat.shape)} != {(B, self.feat_dim)}"
        assert g_summary.shape == (B, summary_dim(self.action_dim)), tuple(g_summary.shape)
        assert u_prev.shape == (B,), tuple(u_prev.shape)
        logits = self.net(torch.cat([feat, g_summary, u_prev[:, None]], -1))
        if enabled is not None:
            logits = torch.where(enabled.to(logits.device), logits, torch.full_like(logits, _MASKED))
        return torch.log_softmax(logits, -1)

    def forward(
        self,
        feat: torch.Tensor,
        g_summary: torch.Tensor,
        u_prev: torch.Tensor,
        enabled: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``w_t`` (B, K) on the simplex."""
        return self.log_weights(feat, g_summary, u_prev, enabled).exp()


def split_budget(
    weights: torch.Tensor, n: int, min_share: float = 0.0, enabled: torch.Tensor | None = None
) -> torch.Tensor:
    """Candidates per expert (B, K) long, summing to ``n`` in every row (module docstring).

    ``w' = min_share * enabled + (1 - K_on * min_share) * w``, then largest-remainder rounding of
    ``n w'``. Disabled experts (``enabled`` false, or zero weight) get no candidates.
    """
    K = weights.shape[1]
    on = (
        torch.ones(K, dtype=torch.bool, device=weights.device)
        if enabled is None
        else enabled.to(weights.device)
    )
    w = torch.where(on, weights.double().clamp(min=0.0), torch.zeros_like(weights, dtype=torch.float64))
    w = w / w.sum(-1, keepdim=True).clamp_min(1e-300)
    k_on = int(on.sum())
    if k_on == 0:
        raise ValueError("split_budget: no expert is enabled")
    w = min_share * on.double() + (1.0 - k_on * min_share) * w
    raw = w * n
    base = raw.floor()
    rem = (n - base.sum(-1, keepdim=True)).round()  # (B, 1), integer in [0, K]
    frac = torch.where(on & (w > 0), raw - base, torch.full_like(raw, -1.0))
    order = torch.argsort(frac, dim=-1, descending=True, stable=True)
    rank = torch.argsort(order, dim=-1)
    counts = (base + (rank < rem).double()).long()
    assert bool((counts.sum(-1) == n).all()), "budget split does not sum to N"
    return counts


def slot_experts(counts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Expert of each candidate slot and its position within that expert's share, both (B, N).

    Slots are laid out expert by expert (RL, MEMORY, RULE) in every row.
    """
    B, K = counts.shape
    n = int(counts[0].sum())
    ends = counts.cumsum(-1)  # (B, K)
    slots = torch.arange(n, device=counts.device).expand(B, n)
    expert = torch.searchsorted(ends, slots.contiguous(), right=True).clamp(max=K - 1)
    starts = ends - counts
    pos = slots - torch.gather(starts, 1, expert)
    return expert, pos


def rectification_weight(u_per_dim: torch.Tensor, cfg: RouterConfig) -> torch.Tensor:
    """``sigma(U_t) = logistic((U_t / (H A) - u_threshold) / u_temperature)`` (eq. target_rectification)."""
    return torch.sigmoid((u_per_dim - cfg.u_threshold) / cfg.u_temperature)


def rectify_targets(y_raw: torch.Tensor, sigma: torch.Tensor, rule_enabled: bool = True) -> torch.Tensor:
    """``y* = (1 - sigma) y_raw + sigma 1_{k_safe}`` (B, K); ``y_raw`` unchanged without a rule expert."""
    if not rule_enabled:
        return y_raw
    onehot = torch.zeros_like(y_raw)
    onehot[:, K_SAFE] = 1.0
    s = sigma[:, None]
    return (1.0 - s) * y_raw + s * onehot


def advantage_weights(adv_raw: torch.Tensor, cfg: RouterConfig) -> torch.Tensor:
    """``A_t = clip(max(A_raw, 0) / (mean max(A_raw, 0) + 1e-8), adv_min, adv_max)`` over the batch."""
    pos = adv_raw.clamp(min=0.0)
    return (pos / (pos.mean() + 1e-8)).clamp(cfg.adv_min, cfg.adv_max)


def gate_loss(
    router: Router,
    feat: torch.Tensor,
    g_summary: torch.Tensor,
    u_prev: torch.Tensor,
    y_raw: torch.Tensor,
    uncertainty: torch.Tensor,
    adv_raw: torch.Tensor,
    enabled: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """eq. L_gate on N planning steps from the traces (module docstring).

    Args (all detached data, ``(N, ...)``): ``feat`` world-model features of ``s_t``; ``g_summary``
    and ``u_prev`` the router inputs traced at ``t`` (``trace.g_summary``, ``trace.u_prev``);
    ``y_raw`` the elite shares (``trace.elite_share``); ``uncertainty`` ``U_t / (H A)``
    (``trace.uncertainty_per_dim``); ``adv_raw`` (``trace.advantage``); ``enabled`` (K,) experts.
    Returns ``(total, {"router/...": float})``.
    """
    cfg = router.cfg
    rule_on = True if enabled is None else bool(enabled[K_SAFE])
    with torch.no_grad():
        sigma = rectification_weight(uncertainty, cfg) if rule_on else torch.zeros_like(uncertainty)
        y_star = rectify_targets(y_raw, sigma, rule_on)
        adv = advantage_weights(adv_raw, cfg)
    log_w = router.log_weights(feat, g_summary, u_prev, enabled)
    w = log_w.exp()
    ce = -(y_star * log_w).sum(-1)
    ent = -(w * log_w).sum(-1)
    total = cfg.loss_weight * (adv * ce - cfg.entropy_bonus * ent).mean()
    with torch.no_grad():
        metrics = {
            "router/loss": float(total.detach()),
            "router/ce": float(ce.mean()),
            "router/entropy": float(ent.mean()),
            "router/sigma": float(sigma.mean()),
            "router/advantage": float(adv.mean()),
            "router/target_rule": float(y_star[:, K_SAFE].mean()),
        }
        for k, name in enumerate(EXPERT_NAMES):
            metrics[f"router/w_{name}"] = float(w[:, k].mean())
    return total, metrics
