"""What the planner executes: its plan's first action, held, or the rule expert's (the shield).

Split from :mod:`wmrmoe_ray.core.planner`, which calls :func:`executed_action` once per decision
after planning; the settings are the planner's (``infeasible_action``, ``shield_budget``,
``shield_brake``, ``shield_dwell``, ``shield_release_brake``, ``shield_release_switch``,
``shield_hold``, ``shield_hold_steer``, ``action_smoothing``, ``accel_envelope``; docs/PLANNER.md,
from "Rule shield" to "Action hold").
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from wmrmoe_ray.core.rule_expert import RuleExpert

if TYPE_CHECKING:  # the planner imports this module; its config is only a type here
    from wmrmoe_ray.core.planner import PlannerConfig


def executed_action(
    cfg: PlannerConfig,
    first: torch.Tensor,
    plan_cost: torch.Tensor,
    prev_action: torch.Tensor | None,
    rule: RuleExpert | None,
    obs: torch.Tensor,
    shield_left: torch.Tensor | None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The plan's first action (B, A) held toward ``prev_action`` (its acceleration capped at the
    rule expert's + ``accel_envelope``), or the rule shield's (held too with ``shield_hold``);
    ``shielded`` (B,) and the shield's dwell steps left after this one (B,).

    The shield acts where it triggers (plan cost above its budget, or the rule expert braking
    harder than ``shield_brake``) and, with ``shield_dwell = n``, on the n steps after a trigger;
    while it is on, ``shield_release_*`` conditions re-arm the dwell as a trigger would."""
    if any(cfg.action_smoothing) and prev_action is not None:
        last = prev_action.to(first.device, first.dtype)
        keep = 1.0 - torch.tensor(cfg.action_smoothing, device=first.device, dtype=first.dtype)

        def hold(a: torch.Tensor) -> torch.Tensor:
            return last + keep * (a - last)
    else:

        def hold(a: torch.Tensor) -> torch.Tensor:
            return a

    action = hold(first)
    B = first.shape[0]
    shielded = torch.zeros(B, dtype=torch.bool, device=first.device)
    left = torch.zeros(B, dtype=torch.long, device=first.device)
    if cfg.infeasible_action == "rule":
        assert rule is not None
        trigger = plan_cost > (cfg.shield_budget if cfg.shield_budget > 0.0 else cfg.cost_budget)
        safe = rule(obs).to(first.dtype).clamp(-1.0, 1.0)
        if cfg.accel_envelope > 0.0:  # the plan accelerates at most this much above the rule expert
            capped = torch.minimum(action[:, :1], safe[:, :1] + cfg.accel_envelope)
            action = torch.cat([capped, action[:, 1:]], -1)
        if cfg.shield_brake > 0.0:  # the rule expert brakes hard on the real observation: trust it
            trigger = trigger | (safe[:, 0] < -cfg.shield_brake)
        shielded = trigger
        if cfg.shield_dwell > 0:
            before = left if shield_left is None else shield_left.to(first.device).long().reshape(B)
            shielded = trigger | (before > 0)
            rearm = trigger
            if cfg.shield_release_brake > 0.0:  # hysteresis: on while the rule expert still brakes
                rearm = rearm | (shielded & (safe[:, 0] < -cfg.shield_release_brake))
            if cfg.shield_release_switch > 0.0:  # on while handing back to the plan would jolt
                w = torch.tensor(cfg.comfort_action_weights, device=first.device, dtype=first.dtype)
                jolt = (action - safe).abs() @ w
                rearm = rearm | (shielded & (jolt > cfg.shield_release_switch))
            left = torch.where(rearm, cfg.shield_dwell, (before - 1).clamp(min=0))
        if cfg.shield_hold:
            safe = hold(safe)
        elif cfg.shield_hold_steer:
            safe = torch.cat([safe[:, :1], hold(safe)[:, 1:]], -1)
        action = torch.where(shielded[:, None], safe, action)
    return action, shielded, left
