"""The RSSM's imagination step packed for planning: one fused step for all candidates.

GMM-CCEM spends almost all its time in ``H x I`` imagination steps over ``B x N`` candidates, each
an ``img_step`` of the prior plus the reward, cost and continuation heads. Written through the
generic :class:`~wmrmoe_ray.core.protocols.LatentDynamics` protocol a step is some 60 small torch
operations, and the one-hot stochastic latent ``z`` enters four matrix products as dense input.
:class:`PackedRSSM` computes the same step with:

- ``z`` kept as its class indices ``(R, G)``: the products of the weights with the one-hot ``z``
  (the prior's input layer and the three heads' first layers) are one ``embedding_bag`` sum over
  ``G`` table rows, not a dense ``(G C)``-wide product (the same sums in another order);
- the layers' biases folded into that table (1/G of a bias in each group's rows);
- the categorical draw made from the unimix probabilities themselves (the reference takes the
  softmax of their logarithm, which is the same distribution), with the same uniform numbers drawn
  from the same generator in the same order as :meth:`RSSMWorldModel.img_step`;
- the step a pure function of tensors (:func:`fused_step`), so ``torch.compile`` can fuse its
  elementwise work (``compiled=True``); eager and compiled steps compute the same values. With
  ``compiled=True`` the closed-loop experts' per-step work (the rule expert on the decoded state,
  the actor's action) is compiled too, for any number of rows: eager, each is a few hundred small
  operations on a few hundred rows.

The weights are read from the model when a :class:`PackedRSSM` is built (once per decision: an
env runner's weights change between decisions); building costs a few small copies.
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Callable

import torch
from torch import nn
from torch.nn import functional as F

from wmrmoe_ray.core.native_step import NativeUnavailable, native_lib, native_step, pad_outputs, unsupported
from wmrmoe_ray.core.protocols import LatentActor, State
from wmrmoe_ray.core.rule_expert import RuleExpert
from wmrmoe_ray.core.sac_lag import TanhGaussianActor
from wmrmoe_ray.core.step_types import Block, ImagStep, StepSpec, StepWeights
from wmrmoe_ray.core.world_model import RSSMWorldModel


def _ln(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor, eps: float) -> torch.Tensor:
    return F.layer_norm(x, (x.shape[-1],), w, b, eps)


def fused_step(
    weights: StepWeights,
    spec: StepSpec,
    deter: torch.Tensor,
    z_in: torch.Tensor,
    action: torch.Tensor,
    u: torch.Tensor | None,
) -> ImagStep:
    """``s_{k+1} ~ p(. | s_k, a_k)`` and the heads at ``s_{k+1}``, for R rows (module docstring).

    ``z_in`` is ``z_k``'s contribution to the input layer (from the previous step, or
    :meth:`PackedRSSM.start`); ``u (R, G, 1)`` the uniform numbers of the categorical draw
    (None: the most likely class, ``sample=False``).
    """
    w = weights
    R = deter.shape[0]
    G, C = spec.groups, spec.classes
    x = torch.addmm(z_in, action, w.in_w_action)
    x = F.silu(_ln(x, *w.in_ln, spec.eps_in))
    parts = _ln(torch.cat([x, deter], -1) @ w.gru_w, *w.gru_ln, spec.eps_gru)
    reset, cand, update = parts.chunk(3, dim=-1)
    cand = torch.tanh(torch.sigmoid(reset) * cand)
    update = torch.sigmoid(update - 1.0)
    h = update * cand + (1.0 - update) * deter
    y = h
    for lw, lb, lnw, lnb, eps in w.prior_body:
        y = F.silu(_ln(torch.addmm(lb, y, lw), lnw, lnb, eps))
    logits = torch.addmm(w.prior_out[1], y, w.prior_out[0]).reshape(R, G, C)
    if u is None:
        index = logits.argmax(-1)
    else:
        probs = torch.softmax(logits, dim=-1)
        if spec.unimix > 0.0:
            probs = (1.0 - spec.unimix) * probs + spec.unimix / C
        index = (probs.cumsum(-1) < u).sum(-1).clamp(max=C - 1)
    gathered = F.embedding_bag(index + w.offsets, w.table, mode="sum")  # (R, hidden + heads)
    if spec.head_layers > 0:
        k, off = spec.head_hidden, spec.hidden
        outs = []
        for i in range(3):
            yi = torch.addmm(gathered[:, off + i * k : off + (i + 1) * k], h, w.heads_w[i])
            yi = F.silu(_ln(yi, *w.heads_ln[i], spec.eps_heads))
            for lw, lb, lnw, lnb, eps in w.head_rest[i]:
                yi = F.silu(_ln(torch.addmm(lb, yi, lw), lnw, lnb, eps))
            outs.append(torch.addmm(w.head_out[i][1], yi, w.head_out[i][0]))
        r_logits, c_logits, cont_logit = outs
    else:
        bins = w.reward_values.shape[0]
        first = torch.addmm(gathered[:, spec.hidden :], h, w.heads_w[0])
        r_logits, c_logits, cont_logit = first.split([bins, bins, 1], dim=-1)
    reward = torch.softmax(r_logits, dim=-1) @ w.reward_values
    cost = torch.softmax(c_logits - w.cost_shift, dim=-1) @ w.cost_values
    cont = torch.sigmoid(cont_logit.squeeze(-1))
    return ImagStep(h, index, gathered[:, : spec.hidden], reward, cost, cont)


@functools.lru_cache(maxsize=1)
def _compiled_step() -> Callable[..., ImagStep]:
    return torch.compile(fused_step, dynamic=False)  # type: ignore[return-value]


def _rule_on_decoded(rule: RuleExpert, model: RSSMWorldModel, feat: torch.Tensor) -> torch.Tensor:
    return rule(model.decode(feat)).to(feat.dtype)


def _actor_actions(actor: TanhGaussianActor, feat: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
    mean, std = actor.params(feat)
    return torch.tanh(mean + std * eps).clamp(-1.0, 1.0)


@functools.lru_cache(maxsize=1)
def _compiled_experts() -> tuple[Callable[..., torch.Tensor], Callable[..., torch.Tensor]]:
    """The closed-loop experts' per-step work, compiled for any number of rows."""
    rule = torch.compile(_rule_on_decoded, dynamic=True)
    actor = torch.compile(_actor_actions, dynamic=True)
    return rule, actor  # type: ignore[return-value]


def _block(layer: nn.Sequential, i: int) -> Block:
    lin, norm = layer[3 * i], layer[3 * i + 1]
    assert isinstance(lin, nn.Linear) and isinstance(norm, nn.LayerNorm)
    w, b = lin.weight.detach().t(), lin.bias.detach()
    return Block(w, b, norm.weight.detach(), norm.bias.detach(), float(norm.eps))


class PackedRSSM:
    """An :class:`RSSMWorldModel`'s planning step with its weights packed (module docstring).

    Rows are ``B x N`` candidates; the latent ``z`` is carried as class indices. Call
    :meth:`start` once, then :meth:`step` per imagined step, :meth:`features` where an expert or
    a value needs ``[h, z]``.
    """

    def __init__(self, model: RSSMWorldModel, compiled: bool = False, native: bool = False) -> None:
        cfg = model.cfg
        self.model = model
        self.compiled = compiled
        G, C = cfg.stoch_groups, cfg.stoch_classes
        S = G * C
        heads = (model.reward_head, model.cost_head, model.cont_head)
        in_lin, in_norm = model.img_in[0], model.img_in[1]
        assert isinstance(in_lin, nn.Linear) and isinstance(in_norm, nn.LayerNorm)
        w_in = in_lin.weight.detach()  # (hidden, S + A): [z, a]
        D = cfg.deter
        if cfg.head_layers > 0:
            first = [_block(h.body, 0) for h in heads]
            heads_full = torch.cat([f.w for f in first], 1)  # (F, 3 k)
            heads_b = torch.cat([f.b for f in first])
            heads_w = tuple(f.w[:D].contiguous() for f in first)
            heads_ln = tuple((f.ln_w, f.ln_b) for f in first)
            rest = tuple(tuple(_block(h.body, i) for i in range(1, cfg.head_layers)) for h in heads)
            outs = tuple((h.out.weight.detach().t(), h.out.bias.detach()) for h in heads)
            eps_heads = first[0].eps
            if any(f.eps != eps_heads for f in first):
                raise ValueError("PackedRSSM: the heads' LayerNorms must share one eps")
        else:
            heads_full = torch.cat([h.out.weight.detach().t() for h in heads], 1)
            heads_b = torch.cat([h.out.bias.detach() for h in heads])
            heads_w = (heads_full[:D].contiguous(),)
            heads_ln, rest, outs, eps_heads = (), ((), (), ()), (), 1e-5
        bias = torch.cat([in_lin.bias.detach(), heads_b])
        gru_norm = model.gru.norm
        shift = model._cost_shift
        self.weights = StepWeights(
            in_w_action=w_in[:, S:].t().contiguous(),
            in_ln=(in_norm.weight.detach(), in_norm.bias.detach()),
            gru_w=model.gru.linear.weight.detach().t(),
            gru_ln=(gru_norm.weight.detach(), gru_norm.bias.detach()),
            prior_body=tuple(_block(model.prior_net.body, i) for i in range(len(model.prior_net.body) // 3)),
            prior_out=(model.prior_net.out.weight.detach().t(), model.prior_net.out.bias.detach()),
            table=torch.cat([w_in[:, :S].t(), heads_full[D:]], 1) + bias / G,
            offsets=torch.arange(G, device=w_in.device) * C,
            heads_w=heads_w,
            heads_ln=heads_ln,
            head_rest=rest,
            head_out=outs,
            reward_values=model.reward_bins.values,
            cost_values=model.cost_bins.values,
            cost_shift=torch.zeros_like(model.cost_bins.values) if shift is None else shift,
        )
        self.spec = StepSpec(
            groups=G,
            classes=C,
            hidden=cfg.hidden,
            head_hidden=cfg.head_hidden,
            head_layers=cfg.head_layers,
            unimix=float(cfg.unimix),
            eps_in=float(in_norm.eps),
            eps_gru=float(gru_norm.eps),
            eps_heads=float(eps_heads),
        )
        self.native = native and _native_ready(self.weights, self.spec)
        self._prepare_native()

    def _prepare_native(self) -> None:
        """The C step's layout of the weights: contiguous read-out vectors, the padded output
        layers (:func:`~wmrmoe_ray.core.native_step.pad_outputs`), the heads' first layers side by side."""
        if not self.native:
            return
        w = self.weights
        self.weights = w._replace(
            reward_values=w.reward_values.contiguous(),
            cost_values=w.cost_values.contiguous(),
            cost_shift=w.cost_shift.contiguous(),
            head_out=pad_outputs(w.head_out),
        )
        self.heads_w = torch.cat(w.heads_w, 1).contiguous()

    def start(self, state: State, n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(deter, index, z_in)`` for ``state (B, ...)`` repeated ``n`` times per entry (B n rows)."""
        deter = state["deter"].repeat_interleave(n, 0)
        index = state["stoch"].argmax(-1).repeat_interleave(n, 0)
        return deter, index, self.z_in(index)

    def z_in(self, index: torch.Tensor) -> torch.Tensor:
        """``z``'s contribution to the input layer, from its class indices (R, G)."""
        return F.embedding_bag(
            index + self.weights.offsets, self.weights.table[:, : self.spec.hidden], mode="sum"
        )

    def draw(self, rows: int, generator: torch.Generator | None, sample: bool) -> torch.Tensor | None:
        """The uniform numbers :meth:`RSSMWorldModel.img_step` draws for ``rows`` rows (or None)."""
        if not sample:
            return None
        dt = self.weights.table.dtype
        dev = self.weights.table.device
        return torch.rand((rows, self.spec.groups, 1), generator=generator, device=dev, dtype=dt)

    def step(
        self,
        deter: torch.Tensor,
        z_in: torch.Tensor,
        action: torch.Tensor,
        generator: torch.Generator | None,
        sample: bool = True,
    ) -> ImagStep:
        u = self.draw(deter.shape[0], generator, sample)
        if self.native:
            out = native_step(self.weights, self.spec, self.heads_w, deter, z_in, action, u)
        elif not self.compiled:
            out = fused_step(self.weights, self.spec, deter, z_in, action, u)
        else:
            # one memory layout per row count: a compiled graph is specialised on its inputs' strides
            c_in, a_in = z_in.contiguous(), action.contiguous()
            out = _compiled_step()(self.weights, self.spec, deter, c_in, a_in, u)
        if self.model.cfg.termination_cost > 0.0:
            out = out._replace(cost=self.model.floored_cost(out.cost, out.cont))
        return out

    def features(self, deter: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """``[h, one_hot(z)]`` (R, F), as :meth:`RSSMWorldModel.features`."""
        onehot = F.one_hot(index, self.spec.classes).to(deter.dtype)
        return torch.cat([deter, onehot.reshape(deter.shape[0], -1)], -1)

    def rule_on_decoded(self, rule: RuleExpert, feat: torch.Tensor) -> torch.Tensor:
        """``g(decode(feat))`` (n, A): the rule expert on imagined states (compiled if asked)."""
        if self.compiled and feat.shape[0] > 1:
            return _compiled_experts()[0](rule, self.model, feat)
        return _rule_on_decoded(rule, self.model, feat)

    def actor_actions(
        self, actor: LatentActor, feat: torch.Tensor, generator: torch.Generator
    ) -> torch.Tensor:
        """``a ~ pi_L(. | feat)`` clipped to [-1, 1], drawing what ``actor.sample`` draws."""
        if not (self.compiled and isinstance(actor, TanhGaussianActor) and feat.shape[0] > 1):
            return actor.sample(feat, generator=generator).clamp(-1.0, 1.0)
        shape = (feat.shape[0], actor.cfg.action_dim)
        eps = torch.randn(shape, generator=generator, device=feat.device, dtype=feat.dtype)
        return _compiled_experts()[1](actor, feat, eps)


def packed(dynamics: object, compiled: bool = False, native: bool = False) -> PackedRSSM | None:
    """A :class:`PackedRSSM` of ``dynamics`` if it is an :class:`RSSMWorldModel`, else None."""
    if isinstance(dynamics, RSSMWorldModel):
        return PackedRSSM(dynamics, compiled=compiled, native=native)
    return None


def kernel_for(dynamics: object, kernel: str) -> PackedRSSM | None:
    """The packed step ``planner.kernel`` names for ``dynamics`` (None: the protocol's path)."""
    if kernel == "reference":
        return None
    return packed(dynamics, compiled=kernel == "compiled", native=kernel == "native")


@functools.lru_cache(maxsize=8)
def _warn_once(reason: str) -> None:
    warnings.warn(f"planner.kernel='native' unavailable ({reason}); using the fused eager step", stacklevel=3)


def _native_ready(weights: StepWeights, spec: StepSpec) -> bool:
    """Whether the C step can run this model here (else a warning, once, and the fused step)."""
    if weights.table.device.type != "cpu":
        return False  # the C step is the CPU's: on a GPU the fused step is the fast one, no warning
    reason = unsupported(weights, spec)
    if reason is None:
        try:
            native_lib()
        except NativeUnavailable as exc:
            reason = str(exc)
    if reason is not None:
        _warn_once(reason)
    return reason is None
