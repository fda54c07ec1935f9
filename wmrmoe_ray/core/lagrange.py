"""The Lagrange multiplier of the long-term expert (paper eq. L_lag), a small standalone class.

Dual ascent on ``L_lag(lambda) = lambda * (d - E[v_c(s_k)])`` with projection onto
``[0, lambda_max]``:

.. math::

    \\lambda_{k+1} = \\Pi_{[0, \\lambda_{max}]}\\big(\\lambda_k + \\alpha\\,(\\hat J_c - d)\\big)

where ``J_c`` is the estimate of the expected discounted cost (the cost critic's mean value on the
imagination start states, or a real-episode estimate) and ``alpha`` the dual learning rate. This is
gradient *descent* on ``L_lag`` (``dL_lag/dlambda = d - J_c``): a cost above the budget raises
lambda, a cost below lowers it, and lambda never goes below 0.

The state (value and update count) is explicit, for checkpoints (SafeDreamer's PID state is lost
on restore; ours is not) and for syncing lambda to the EnvRunners with the weights.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from wmrmoe_ray.core.strict_config import ConfigError, check_range


@dataclass(frozen=True)
class LagrangeConfig:
    """Dual ascent on lambda toward the cost budget ``d`` (paper eq. L_lag)."""

    budget: float = 1.0  # d: budget on the expected discounted cost J_c (units of cost)
    init: float = 0.0  # lambda_0
    lr: float = 1e-2  # alpha: dual step per update, lambda per unit of cost above the budget
    max_value: float = 100.0  # lambda_max: projection cap (inf allowed), keeps early overshoot bounded

    def validate(self) -> None:
        check_range("lagrange.budget", self.budget, 0.0)
        check_range("lagrange.lr", self.lr, 0.0, lo_open=True)
        check_range("lagrange.max_value", self.max_value, 0.0, lo_open=True)
        check_range("lagrange.init", self.init, 0.0, self.max_value)
        if math.isnan(self.budget):
            raise ConfigError("lagrange.budget is NaN; give a number >= 0.")


def projected_step(value: float, step: float, violation: float, max_value: float) -> float:
    """One projected dual-ascent step: ``clip(value + step * violation, 0, max_value)``."""
    return min(max(value + step * violation, 0.0), max_value)


class Lagrange:
    """Projected dual ascent on lambda >= 0 (see module docstring for the update rule)."""

    def __init__(self, cfg: LagrangeConfig | None = None) -> None:
        self.cfg = cfg or LagrangeConfig()
        self.cfg.validate()
        self._value = float(self.cfg.init)
        self._updates = 0

    @property
    def value(self) -> float:
        """Current lambda (pass it explicitly to the planner and to the actor loss)."""
        return self._value

    def loss(self, cost_estimate: float) -> float:
        """``L_lag = lambda (d - J_c)`` at the current lambda (for logging)."""
        return self._value * (self.cfg.budget - float(cost_estimate))

    def update(self, cost_estimate: float) -> dict[str, float]:
        """One dual step with the estimate ``J_c``; returns ``lagrange/...`` metrics."""
        jc = float(cost_estimate)
        if not math.isfinite(jc):
            raise ValueError(f"cost estimate must be finite, got {cost_estimate!r}")
        violation = jc - self.cfg.budget
        self._value = projected_step(self._value, self.cfg.lr, violation, self.cfg.max_value)
        self._updates += 1
        return {
            "lagrange/lambda": self._value,
            "lagrange/cost_estimate": jc,
            "lagrange/violation": violation,
            "lagrange/loss": self.loss(jc),
        }

    def state_dict(self) -> dict[str, Any]:
        return {"value": self._value, "updates": self._updates, "config": dict(vars(self.cfg))}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        value = float(state["value"])
        if not 0.0 <= value <= self.cfg.max_value:
            raise ValueError(f"lambda {value} from the checkpoint is outside [0, {self.cfg.max_value}]")
        self._value = value
        self._updates = int(state.get("updates", 0))

    @property
    def updates(self) -> int:
        return self._updates
