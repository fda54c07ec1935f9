"""The contracts between the world model, the experts and the planner.

The planner and the experts depend only on these protocols, so they can be tested with a fake
world model (Acme's MPPI test) and the RSSM can change without touching them.

Shapes use one alphabet (STYLE): B batch, T time, H horizon, N candidates, E elites, K experts,
M mixture components, A action dims, D observation dims, F latent feature dims.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol, runtime_checkable

import torch

State = dict[str, torch.Tensor]
"""A latent state: every tensor has the same leading batch dims (e.g. ``(B,)`` or ``(B*N,)``)."""


class Prediction(NamedTuple):
    """Per-step predictions of the world model's heads, in the env's own units."""

    reward: torch.Tensor  # (...,)
    cost: torch.Tensor  # (...,) >= 0
    cont: torch.Tensor  # (...,) probability in [0, 1] that the episode continues after this step


@runtime_checkable
class LatentDynamics(Protocol):
    """What planning needs from a world model."""

    @property
    def feat_dim(self) -> int: ...

    def img_step(self, state: State, action: torch.Tensor) -> State:
        """Prior transition ``s_{t+1} ~ p(s_{t+1} | s_t, a_t)``; ``action`` is ``(..., A)``."""
        ...

    def features(self, state: State) -> torch.Tensor:
        """``(..., F)`` features that the heads, the actor and the router read."""
        ...

    def predict(self, feat: torch.Tensor) -> Prediction:
        """Reward, cost and continuation predicted for the step that ended in ``feat``."""
        ...

    def decode(self, feat: torch.Tensor) -> torch.Tensor:
        """``(..., D)`` mean of the decoder: a normalised observation (for the rule expert)."""
        ...


@runtime_checkable
class LatentActor(Protocol):
    """The long-term expert's policy as the planner samples it."""

    def sample(self, feat: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """``(..., A)`` actions in [-1, 1]."""
        ...


def expand_state(state: State, n: int) -> State:
    """``(B, ...)`` -> ``(B * n, ...)``, each batch entry repeated n times consecutively."""
    return {k: v.repeat_interleave(n, dim=0) for k, v in state.items()}


def index_state(state: State, index: torch.Tensor) -> State:
    return {k: v[index] for k, v in state.items()}
