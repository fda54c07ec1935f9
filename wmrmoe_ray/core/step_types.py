"""The tensors of one packed RSSM imagination step (core/imagination.py, core/native_step.py)."""

from __future__ import annotations

from typing import NamedTuple

import torch


class Block(NamedTuple):
    """One ``Linear -> LayerNorm -> SiLU`` block, the weight transposed for ``x @ w``."""

    w: torch.Tensor  # (in, out)
    b: torch.Tensor
    ln_w: torch.Tensor
    ln_b: torch.Tensor
    eps: float


class StepWeights(NamedTuple):
    """Everything :func:`fused_step` reads, as plain tensors (inputs of a compiled graph)."""

    in_w_action: torch.Tensor  # (A, hidden): the action rows of the prior's input layer
    in_ln: tuple[torch.Tensor, torch.Tensor]
    gru_w: torch.Tensor  # (hidden + deter, 3 deter)
    gru_ln: tuple[torch.Tensor, torch.Tensor]
    prior_body: tuple[Block, ...]
    prior_out: tuple[torch.Tensor, torch.Tensor]
    # (G C, hidden + 3 head_hidden): z's columns of the input layer and of the heads' first layers,
    # each row also holding 1/G of those layers' biases (a sum over the G groups adds each once)
    table: torch.Tensor
    offsets: torch.Tensor  # (G,) long: g * C
    heads_w: tuple[torch.Tensor, ...]  # per head (deter, head_hidden): the first layer on h
    # (or, without hidden layers, one (deter, 2 bins + 1) output layer of all three)
    heads_ln: tuple[tuple[torch.Tensor, torch.Tensor], ...]  # per head: its first LayerNorm
    head_rest: tuple[tuple[Block, ...], ...]  # per head: its later hidden layers
    head_out: tuple[tuple[torch.Tensor, torch.Tensor], ...]  # per head: (w, b) of its output layer
    reward_values: torch.Tensor  # (bins,)
    cost_values: torch.Tensor  # (bins,)
    cost_shift: torch.Tensor  # (bins,) subtracted from the cost logits (zeros when not unweighting)


class StepSpec(NamedTuple):
    """The static part of a step (Python numbers: part of a compiled graph's key)."""

    groups: int
    classes: int
    hidden: int
    head_hidden: int
    head_layers: int
    unimix: float
    eps_in: float
    eps_gru: float
    eps_heads: float


class ImagStep(NamedTuple):
    """One imagined step for R rows."""

    deter: torch.Tensor  # (R, deter) h_{k+1}
    classes: torch.Tensor  # (R, G) long: the classes of z_{k+1}
    z_in: torch.Tensor  # (R, hidden): z_{k+1}'s contribution to the next step's input layer
    reward: torch.Tensor  # (R,)
    cost: torch.Tensor  # (R,)
    cont: torch.Tensor  # (R,)
