"""The rule safety layer: hand rules around the planner's action, apart from the method.

WM-RMoE (the paper's method) executes the first action of GMM-CCEM's chosen plan
(:func:`wmrmoe_ray.core.planner.plan`, ``PlanResult.action``). Everything here overrides or reshapes
that action by hand rules, so it is *not* the method: it is an opt-in layer applied after the
planner, off in every preset, switched on with ``safety.layer = "rule"`` (``wmrmoe train/eval
--safety-layer rule``), and reported in its own result rows (docs/PLANNER.md "Rule safety layer").

What it does, in order, on the real observation ``o_t``:

- **hold**: the plan's action is moved only part of the way from the previous executed action,
  ``a = a_prev + (1 - s) (a_plan - a_prev)`` per dimension (``action_smoothing``);
- **acceleration envelope**: the plan's acceleration is capped at the IDM-MOBIL expert's plus
  ``accel_envelope``;
- **shield**: IDM-MOBIL's action replaces the plan's where a trigger fires (the chosen plan's
  predicted H-step cost above ``budget``, or IDM-MOBIL braking harder than ``brake``), and for
  ``dwell`` steps after the last trigger; while it is on, IDM-MOBIL still braking harder than
  ``release_brake``, or a hand-back costing more than ``release_switch`` of comfort, re-arm the dwell.

The layer's IDM-MOBIL expert is the method's ``rule`` config with the layer's own lane-keeping gain
and heading look-ahead (``rule_recentre_kp_heading``, ``rule_heading_lookahead``). The defaults are
the values the earlier shielded ``cpu`` preset used (chosen by evaluation screens, docs/TRAINING.md).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal, NamedTuple

import torch

from wmrmoe_ray.core.layout import DEFAULT_LAYOUT, Layout
from wmrmoe_ray.core.rule_expert import RuleExpert, RuleExpertConfig
from wmrmoe_ray.core.strict_config import ConfigError, check_range


@dataclass(frozen=True)
class SafetyLayerConfig:
    """The rule safety layer's settings (module docstring); ``layer = "off"`` ignores the rest."""

    layer: Literal["off", "rule"] = "off"
    budget: float = 0.4  # the shield acts when the chosen plan's C > budget (0: the planner's d_H)
    brake: float = 0.6  # ... or when IDM-MOBIL's acceleration is below -brake (0: off)
    dwell: int = 5  # steps the shield stays on after its last trigger (0: only on triggering steps)
    release_brake: float = 0.3  # while on, IDM-MOBIL braking below -release_brake re-arms (0: off)
    release_switch: float = 0.2  # while on, a hand-back jolt above this re-arms (0: off)
    switch_weights: tuple[float, float] = (0.2, 1.0)  # jolt = w_a |da| + w_s |ds| (the env's w_a, w_s)
    action_smoothing: tuple[float, float] = (0.5, 0.5)  # hold factor s per dim ([0, 0]: off)
    hold_shield: bool = False  # the hold applies to the shield's action too
    hold_shield_steer: bool = False  # ... to the shield's steering only
    accel_envelope: float = 0.4  # the plan's acceleration <= IDM-MOBIL's + this (0: off)
    rule_recentre_kp_heading: float = 2.5  # the layer's IDM-MOBIL: lane-keeping heading gain [1/s]
    rule_heading_lookahead: float = 1.0  # ... and its heading look-ahead [s]

    @property
    def on(self) -> bool:
        return self.layer == "rule"

    def validate(self) -> None:
        if self.layer not in ("off", "rule"):
            raise ConfigError(f"safety.layer={self.layer!r}; choose 'off' (the method alone) or 'rule'.")
        check_range("safety.budget", self.budget, 0.0)
        check_range("safety.brake", self.brake, 0.0, 1.0)
        check_range("safety.dwell", self.dwell, 0, 1_000)
        check_range("safety.release_brake", self.release_brake, 0.0, 1.0)
        check_range("safety.release_switch", self.release_switch, 0.0)
        check_range("safety.accel_envelope", self.accel_envelope, 0.0, 2.0)
        check_range("safety.rule_recentre_kp_heading", self.rule_recentre_kp_heading, 0.0, 100.0)
        check_range("safety.rule_heading_lookahead", self.rule_heading_lookahead, 0.0, 10.0)
        if len(self.action_smoothing) != 2 or not all(0.0 <= float(s) < 1.0 for s in self.action_smoothing):
            raise ConfigError(
                f"safety.action_smoothing={self.action_smoothing!r}: give one hold factor in [0, 1) "
                "per action dimension (acceleration, steering), e.g. [0.5, 0.5]; [0, 0] is off."
            )
        if len(self.switch_weights) != 2 or min(self.switch_weights) < 0.0:
            raise ConfigError(
                f"safety.switch_weights={self.switch_weights!r}: give two weights >= 0 (w_a, w_s), "
                "e.g. [0.2, 1.0] (the env's reward.w_a, reward.w_s)."
            )

    def rule_config(self, base: RuleExpertConfig) -> RuleExpertConfig:
        """The layer's IDM-MOBIL settings: ``base`` with the layer's lane keeping and look-ahead."""
        return dataclasses.replace(
            base,
            recentre_kp_heading=self.rule_recentre_kp_heading,
            heading_lookahead=self.rule_heading_lookahead,
        )


class SafetyOutput(NamedTuple):
    action: torch.Tensor  # (B, A) what is executed
    shielded: torch.Tensor  # (B,) bool: IDM-MOBIL's action replaced the plan's
    left: torch.Tensor  # (B,) long: steps the shield stays on after this one (dwell)


class RuleSafetyLayer:
    """The layer for B envs; stateless (the dwell count is passed in and returned)."""

    def __init__(
        self,
        cfg: SafetyLayerConfig,
        cost_budget: float,
        *,
        rule: RuleExpert | None = None,
        rule_cfg: RuleExpertConfig | None = None,
        layout: Layout = DEFAULT_LAYOUT,
    ) -> None:
        cfg.validate()
        self.cfg = cfg
        self.budget = cfg.budget if cfg.budget > 0.0 else cost_budget
        if rule is None:
            rule = RuleExpert(layout, cfg.rule_config(rule_cfg or RuleExpertConfig()))
        self.rule = rule

    def __call__(
        self,
        plan_action: torch.Tensor,
        plan_cost: torch.Tensor,
        prev_action: torch.Tensor | None,
        obs: torch.Tensor,
        left: torch.Tensor | None = None,
    ) -> SafetyOutput:
        """The executed action for the plan's first action ``(B, A)`` and its predicted cost ``(B,)``;
        ``prev_action`` the previous executed action (None: no hold), ``left`` the previous step's
        ``SafetyOutput.left`` (None: no dwell carried over)."""
        cfg = self.cfg
        first = plan_action
        B = first.shape[0]
        if any(cfg.action_smoothing) and prev_action is not None:
            last = prev_action.to(first.device, first.dtype)
            keep = 1.0 - torch.tensor(cfg.action_smoothing, device=first.device, dtype=first.dtype)

            def hold(a: torch.Tensor) -> torch.Tensor:
                return last + keep * (a - last)
        else:

            def hold(a: torch.Tensor) -> torch.Tensor:
                return a

        action = hold(first)
        trigger = plan_cost.to(first.device) > self.budget
        safe = self.rule(obs.to(first.device)).to(first.dtype).clamp(-1.0, 1.0)
        if cfg.accel_envelope > 0.0:
            capped = torch.minimum(action[:, :1], safe[:, :1] + cfg.accel_envelope)
            action = torch.cat([capped, action[:, 1:]], -1)
        if cfg.brake > 0.0:
            trigger = trigger | (safe[:, 0] < -cfg.brake)
        shielded = trigger
        new_left = torch.zeros(B, dtype=torch.long, device=first.device)
        if cfg.dwell > 0:
            before = new_left if left is None else left.to(first.device).long().reshape(B)
            shielded = trigger | (before > 0)
            rearm = trigger
            if cfg.release_brake > 0.0:
                rearm = rearm | (shielded & (safe[:, 0] < -cfg.release_brake))
            if cfg.release_switch > 0.0:
                w = torch.tensor(cfg.switch_weights, device=first.device, dtype=first.dtype)
                jolt = (action - safe).abs() @ w
                rearm = rearm | (shielded & (jolt > cfg.release_switch))
            new_left = torch.where(rearm, cfg.dwell, (before - 1).clamp(min=0))
        if cfg.hold_shield:
            safe = hold(safe)
        elif cfg.hold_shield_steer:
            safe = torch.cat([safe[:, :1], hold(safe)[:, 1:]], -1)
        action = torch.where(shielded[:, None], safe, action)
        return SafetyOutput(action, shielded, new_left)


# -- configs saved before the layer left PlannerConfig (checkpoints, runs to resume) -------------
OLD_PLANNER_KEYS: dict[str, str] = {
    "shield_budget": "budget",
    "shield_brake": "brake",
    "shield_dwell": "dwell",
    "shield_release_brake": "release_brake",
    "shield_release_switch": "release_switch",
    "shield_hold": "hold_shield",
    "shield_hold_steer": "hold_shield_steer",
    "action_smoothing": "action_smoothing",
    "accel_envelope": "accel_envelope",
}


def moved_key_hint(section: str, key: str) -> str | None:
    """The message for a key that moved from ``planner`` to ``safety`` (None: not one of them)."""
    if section != "planner":
        return None
    if key == "infeasible_action":
        return (
            "planner.infeasible_action is gone: the rule shield is the rule safety layer now, off by "
            "default; switch it on with safety.layer=rule (--safety-layer rule). The planner always "
            "falls back to the lowest-cost plan."
        )
    if key in OLD_PLANNER_KEYS:
        return (
            f"planner.{key} moved to safety.{OLD_PLANNER_KEYS[key]} (the rule safety layer, off by default; "
            "--safety-layer rule switches it on)."
        )
    return None


def migrate_saved(method: dict) -> dict:
    """A method config saved before the safety layer existed -> today's layout (a copy).

    ``planner.infeasible_action = "rule"`` becomes ``safety.layer = "rule"`` with the shield's
    saved settings (a shield budget of 0 meant d_H, as ``safety.budget = 0`` does); the layer's
    IDM-MOBIL takes the saved rule expert's lane keeping and look-ahead, which the saved method's
    own rule expert keeps too (it was trained with them). Any other value becomes
    ``safety.layer = "off"`` with the layer's defaults (the saved shield settings were inert)."""
    planner = dict(method.get("planner", {}))
    moved = {k: planner.pop(k) for k in list(planner) if k in OLD_PLANNER_KEYS}
    kind = planner.pop("infeasible_action", None)
    if kind is None and not moved:
        return method
    if kind != "rule":  # the shield's settings were inert: the layer is off, with its defaults
        return {**method, "planner": planner, "safety": {"layer": "off", **dict(method.get("safety", {}))}}
    safety = {OLD_PLANNER_KEYS[k]: v for k, v in moved.items()}
    safety["layer"] = "rule"
    if "comfort_action_weights" in planner:  # the release switch priced jolts with the comfort weights
        safety["switch_weights"] = planner["comfort_action_weights"]
    rule = method.get("rule", {})
    safety["rule_recentre_kp_heading"] = rule.get("recentre_kp_heading", 0.0)
    safety["rule_heading_lookahead"] = rule.get("heading_lookahead", 0.0)
    return {**method, "planner": planner, "safety": {**safety, **dict(method.get("safety", {}))}}
