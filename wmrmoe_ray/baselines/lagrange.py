"""The Lagrange multiplier of the SAC-Lag baseline, from real episode costs (no torch, no Ray).

Each training iteration gives ``J_c``, the mean cost of the recent training episodes, against the
limit ``d``. The PID Lagrangian (Stooke, Achiam and Abbeel 2020, "Responsive Safety in RL by PID
Lagrangian Methods"; OmniSafe's ``PIDLagrangian``):

.. math::

    e_k = J_k - d, \\quad I_k = \\Pi_{[0, \\lambda_{max}]}(I_{k-1} + k_i e_k), \\quad
    D_k = k_d \\max(0, \\bar J_k - \\bar J_{k-1}), \\quad
    \\lambda_k = \\Pi_{[0, \\lambda_{max}]}(k_p e_k + I_k + D_k)

with ``\\bar J`` an exponential moving average of ``J`` (rate ``1 - ema``). The integral is held in
``[0, lambda_max]`` (anti-windup): with ``kp = kd = 0`` it is then exactly projected dual ascent,
``lambda <- clip(lambda + ki (J - d), 0, lambda_max)`` started at ``init`` (OmniSafe's ``Lagrange``;
the step of :func:`wmrmoe_ray.core.lagrange.projected_step`, which the method's multiplier takes),
and a multiplier at its cap falls on the first iteration under the limit. The state is plain
numbers, for checkpoints.
"""

from __future__ import annotations

import math
from typing import Any

from wmrmoe_ray.core.lagrange import projected_step


class PIDLagrange:
    def __init__(
        self,
        cost_limit: float,
        *,
        init: float = 0.0,
        ki: float = 0.01,
        kp: float = 0.0,
        kd: float = 0.0,
        ema: float = 0.9,
        max_value: float = 100.0,
    ) -> None:
        self.cost_limit = float(cost_limit)
        self.ki, self.kp, self.kd, self.ema, self.max_value = (
            float(ki),
            float(kp),
            float(kd),
            float(ema),
            float(max_value),
        )
        self.integral = float(init)
        self.smoothed: float | None = None
        self.value = min(max(float(init), 0.0), self.max_value)
        self.updates = 0

    @classmethod
    def from_settings(cls, s: Any) -> PIDLagrange:
        return cls(s.cost_limit, init=s.init, ki=s.ki, kp=s.kp, kd=s.kd, ema=s.ema, max_value=s.max_value)

    def update(self, episode_cost: float) -> float:
        """One step with the recent episodes' mean cost ``J``; returns the new lambda. A NaN ``J``
        (no episode finished yet) leaves everything as it is."""
        j = float(episode_cost)
        if math.isnan(j):
            return self.value
        if math.isinf(j):
            raise ValueError(f"episode cost must be finite, got {episode_cost!r}")
        error = j - self.cost_limit
        self.integral = projected_step(self.integral, self.ki, error, self.max_value)
        before = self.smoothed if self.smoothed is not None else j
        self.smoothed = self.ema * before + (1.0 - self.ema) * j
        derivative = self.kd * max(0.0, self.smoothed - before)
        self.value = min(max(self.kp * error + self.integral + derivative, 0.0), self.max_value)
        self.updates += 1
        return self.value

    def state_dict(self) -> dict[str, Any]:
        return {
            "value": self.value,
            "integral": self.integral,
            "smoothed": self.smoothed,
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.value = float(state["value"])
        self.integral = float(state["integral"])
        self.smoothed = None if state.get("smoothed") is None else float(state["smoothed"])
        self.updates = int(state.get("updates", 0))
