"""The method's whole configuration and its named presets (DESIGN sec. 6).

:class:`MethodConfig` aggregates every component's frozen config plus the training knobs that the
RLlib learner and env runners read. :meth:`MethodConfig.from_preset` is strict: an unknown key
(at any depth) is an error naming the nearest valid key, a bad value an error that says the allowed
range (``strict_config``).

Presets:

- ``debug``: tiny sizes, runs end to end in seconds; for tests.
- ``cpu``: one planning decision <= 50 ms on one CPU thread at B = 1 (measured with
  ``wmrmoe bench planner --preset cpu --json``; figures in docs/PLANNER.md); the default of
  ``wmrmoe train``.
- ``paper``: the paper's scale (H = 15, thousands of candidates) for GPU machines and clusters.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, NamedTuple

import torch

from wmrmoe_ray.core.lagrange import Lagrange, LagrangeConfig
from wmrmoe_ray.core.layout import ACTION_DIM, DEFAULT_LAYOUT
from wmrmoe_ray.core.planner import PlannerConfig
from wmrmoe_ray.core.router import Router, RouterConfig
from wmrmoe_ray.core.rule_expert import RuleExpert, RuleExpertConfig
from wmrmoe_ray.core.sac_lag import ExpertConfig, LongTermExpert
from wmrmoe_ray.core.strict_config import ConfigError, check_range, from_mapping, to_dict
from wmrmoe_ray.core.world_model import RSSMWorldModel, WorldModelConfig


@dataclass(frozen=True)
class TrainingConfig:
    """What the learner and env runners need beyond the components' own settings.

    Batch size B and sequence length T are ``world_model.batch_size`` / ``world_model.seq_len``
    (the router is distilled on the same replayed sequences); the imagination horizon is
    ``expert.horizon``; learning rates sit with their component (``world_model.lr``,
    ``expert.actor_lr`` / ``critic_lr``, ``router.lr``, ``lagrange.lr``).
    """

    replay_capacity: int = 1_000_000  # env steps kept in the replay buffer
    training_ratio: float = 64.0  # replayed steps (B * T per update) per env step sampled
    prefill_steps: int = 5_000  # env steps collected with the prefill policy before the first update
    # acts until the planner takes over; "explore" = rule expert + noise + bursts + an aggressive
    # variant (core/agent.py), so the world model sees departures and collisions before planning
    prefill_policy: Literal["explore", "rule", "random"] = "explore"
    prefill_noise: float = 0.3  # std of Gaussian noise on the prefill policy's action (collisions)
    prefill_burst_prob: float = 0.03  # "explore": per-step probability to start a burst of one action
    prefill_burst_len: tuple[int, int] = (5, 20)  # [steps] burst length range
    prefill_burst_steer: float = 0.4  # bound of a swerving burst's steering [normalised action]
    prefill_aggressive_prob: float = 0.5  # "explore": episodes driven by an aggressive rule expert
    prefill_aggressive_v0: float = 36.0  # [m/s] its desired speed
    prefill_aggressive_headway: float = 0.4  # [s] its time headway
    planner_start_steps: int = 10_000  # env steps before the planner acts (world model warm by then)
    explore_noise: float = 0.0  # std of Gaussian noise on the planned action while training
    lagrange_source: Literal["critic", "episodes"] = "critic"  # J_c of the dual step (lagrange.py)
    lagrange_every: int = 1  # learner updates per dual step on lambda
    target_every: int = 1  # learner updates per EMA step of the slow critics
    router_start_steps: int = 10_000  # env steps before router distillation (needs planner traces)
    imagine_starts: int = 0  # posterior states the expert imagines from per update (0: all B * T)
    # cost-prioritised replay (rllib/replay.py): this share of each batch's windows holds a row
    # whose cost is >= cost_replay_threshold (collisions and departures cost 5)
    cost_replay_fraction: float = 0.0
    cost_replay_threshold: float = 1.0
    seed: int = 0

    def validate(self) -> None:
        check_range("training.replay_capacity", self.replay_capacity, 1)
        check_range("training.training_ratio", self.training_ratio, 0.0, lo_open=True)
        check_range("training.prefill_steps", self.prefill_steps, 0)
        check_range("training.prefill_noise", self.prefill_noise, 0.0, 2.0)
        check_range("training.prefill_burst_prob", self.prefill_burst_prob, 0.0, 1.0)
        lo, hi = self.prefill_burst_len
        if not 1 <= lo <= hi:
            raise ConfigError(f"training.prefill_burst_len={[lo, hi]} must be [low >= 1, high >= low].")
        check_range("training.prefill_burst_steer", self.prefill_burst_steer, 0.0, 1.0)
        check_range("training.prefill_aggressive_prob", self.prefill_aggressive_prob, 0.0, 1.0)
        check_range("training.prefill_aggressive_v0", self.prefill_aggressive_v0, 1.0, 60.0)
        check_range("training.prefill_aggressive_headway", self.prefill_aggressive_headway, 0.01, 5.0)
        check_range("training.planner_start_steps", self.planner_start_steps, 0)
        check_range("training.explore_noise", self.explore_noise, 0.0, 2.0)
        check_range("training.lagrange_every", self.lagrange_every, 1)
        check_range("training.target_every", self.target_every, 1)
        check_range("training.router_start_steps", self.router_start_steps, 0)
        check_range("training.imagine_starts", self.imagine_starts, 0)
        check_range("training.cost_replay_fraction", self.cost_replay_fraction, 0.0, 1.0)
        check_range("training.cost_replay_threshold", self.cost_replay_threshold, 0.0, lo_open=True)
        check_range("training.seed", self.seed, 0)
        if self.planner_start_steps < self.prefill_steps:
            raise ConfigError(
                f"training.planner_start_steps={self.planner_start_steps} is below training.prefill_steps="
                f"{self.prefill_steps}: the planner would act before the world model has trained; "
                f"raise planner_start_steps to at least {self.prefill_steps}."
            )


@dataclass(frozen=True)
class MethodConfig:
    """Everything WM-RMoE needs: components, planner, router, rule expert, training knobs."""

    world_model: WorldModelConfig = field(default_factory=WorldModelConfig)
    expert: ExpertConfig = field(default_factory=ExpertConfig)
    lagrange: LagrangeConfig = field(default_factory=LagrangeConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    router: RouterConfig = field(default_factory=RouterConfig)
    rule: RuleExpertConfig = field(default_factory=RuleExpertConfig)
    training: TrainingConfig = field(default_factory=TrainingConfig)

    def validate(self) -> None:
        for part in (self.world_model, self.expert, self.lagrange, self.planner, self.router, self.rule):
            part.validate()
        self.training.validate()
        dims = {
            "world_model.action_dim": self.world_model.action_dim,
            "expert.action_dim": self.expert.action_dim,
            "planner.action_dim": self.planner.action_dim,
        }
        if len(set(dims.values())) != 1 or ACTION_DIM not in dims.values():
            raise ConfigError(
                f"action dims disagree ({dims}); the CMDP's action is [a, delta]: "
                f"set all of them to {ACTION_DIM}."
            )
        if self.world_model.obs_dim != DEFAULT_LAYOUT.obs_dim:
            raise ConfigError(
                f"world_model.obs_dim={self.world_model.obs_dim} but the observation layout has "
                f"{DEFAULT_LAYOUT.obs_dim} features (core/layout.py); set it to {DEFAULT_LAYOUT.obs_dim}."
            )
        if self.training.prefill_steps < self.world_model.seq_len:
            raise ConfigError(
                f"training.prefill_steps={self.training.prefill_steps} is shorter than one replayed sequence "
                f"(world_model.seq_len={self.world_model.seq_len}); raise prefill_steps."
            )

    # -- loading ---------------------------------------------------------------------------
    @staticmethod
    def from_dict(data: Mapping[str, Any] | None) -> MethodConfig:
        """Strict: unknown keys and bad values raise :class:`ConfigError`."""
        return from_mapping(MethodConfig, data)

    @staticmethod
    def from_preset(name: str, overrides: Mapping[str, Any] | None = None) -> MethodConfig:
        """Preset ``name`` (``debug``, ``cpu``, ``paper``) with nested ``overrides`` merged in."""
        if name not in PRESETS:
            near = difflib.get_close_matches(name, list(PRESETS), n=1, cutoff=0.4)
            hint = f" Did you mean {near[0]!r}?" if near else ""
            raise ConfigError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}.{hint}")
        return MethodConfig.from_dict(_merge(PRESETS[name], overrides or {}))

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)

    def replace(self, **changes: Any) -> MethodConfig:
        return MethodConfig.from_dict(_merge(self.to_dict(), changes))


def _merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(dict(base))
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _merge(out[k], v)
        elif dataclasses.is_dataclass(v) and not isinstance(v, type):
            out[k] = to_dict(v)
        else:
            out[k] = v
    return out


class MethodParts(NamedTuple):
    """The trainable and fixed parts built from a :class:`MethodConfig` (random weights)."""

    world_model: RSSMWorldModel
    expert: LongTermExpert
    router: Router
    rule: RuleExpert
    lagrange: Lagrange


def build_parts(cfg: MethodConfig, device: torch.device | str = "cpu") -> MethodParts:
    """Build every part of the method from ``cfg`` on ``device``."""
    wm = RSSMWorldModel(cfg.world_model, device=device)
    expert = LongTermExpert(wm.feat_dim, cfg.expert, device=device)
    router = Router(wm.feat_dim, cfg.planner.action_dim, cfg.router).to(device)
    return MethodParts(wm, expert, router, RuleExpert(DEFAULT_LAYOUT, cfg.rule), Lagrange(cfg.lagrange))


# -- presets ------------------------------------------------------------------------------------
# Only the values that differ from the dataclass defaults; every preset is validated by
# tests/test_presets.py. Sizes of the cpu preset come from `wmrmoe bench planner` (docs/PLANNER.md).
PRESETS: dict[str, dict[str, Any]] = {
    "debug": {
        "world_model": {
            "deter": 16,
            "stoch_groups": 4,
            "stoch_classes": 4,
            "hidden": 16,
            "layers": 1,
            "head_hidden": 16,
            "bins": 15,
            "batch_size": 2,
            "seq_len": 8,
        },
        "expert": {"hidden": 16, "layers": 1, "critic_hidden": 16, "critic_layers": 1, "horizon": 3},
        "planner": {
            "horizon": 3,
            "candidates": 16,
            "iterations": 2,
            "elites": 4,
            "components": 2,
            "em_iters": 2,
        },
        "router": {"hidden": 8},
        "training": {
            "replay_capacity": 1_000,
            "training_ratio": 8.0,
            "prefill_steps": 16,
            "planner_start_steps": 16,
            "router_start_steps": 16,
        },
    },
    "cpu": {
        "world_model": {
            "deter": 64,
            "stoch_groups": 8,
            "stoch_classes": 8,
            "hidden": 64,
            "layers": 2,
            "head_hidden": 64,
            "head_layers": 1,
        },
        "expert": {"hidden": 64, "critic_hidden": 64},
        # one refit per decision (the paper's Fig. 8: "a single optimization cycle" per step; the
        # memory expert carries the optimisation across decisions), 1 s of look-ahead
        "planner": {
            "horizon": 10,
            "candidates": 128,
            "iterations": 1,
            "elites": 24,
            "components": 3,
            "em_iters": 3,
            # the heaviest final component's mean, not the single best candidate: under a young
            # world model the argmax over 128 noisy return estimates picks outliers
            "execute": "top_component",
            # d_H: a margin below the cost the young world model under-predicts before crashes
            # (crash audit in docs/TRAINING.md: 1.48 predicted vs 8.1 realised with d_H = 1.5)
            "cost_budget": 0.75,
            # the rule expert acts when the chosen plan is predicted infeasible (the paper's rule
            # "safety shield"), the planner prices the comfort cost of the change its next action
            # makes, and the executed action is held halfway toward the previous one (docs/PLANNER.md).
            # Eval-only variants of the previous cpu checkpoint, seed bank 1, 48 episodes each:
            # medium SR 93.8 -> 100 %, AER 66.7 -> 72.5; low 93.8 -> 97.9 %, 127.7 -> 143.6
            # (docs/TRAINING.md)
            "infeasible_action": "rule",
            # the shield acts above C = 0.4, below d_H: eval-only on the previous cpu checkpoint,
            # seed bank 1, collisions 1 / 2 / 6 -> 1 / 0 / 2 at low / medium (100 eps) / high
            # (48 eps); C > 0.25 shielded more and crashed more at low (3) (docs/TRAINING.md)
            "shield_budget": 0.4,
            # the 1 s horizon is myopic about speed: the known efficiency value of the decoded final
            # speed held 5 more steps; the shield also acts when the rule expert brakes below
            # -0.6 (-3 m/s^2) on the real observation (docs/TRAINING.md "Speed value")
            "speed_value_steps": 5,
            "shield_brake": 0.6,
            # the shield stays on 5 steps after its last trigger: without it the executed action
            # chattered between plan and shield on half the steps (eval-only on the stop-12
            # checkpoint, seed bank 1, 32 eps: comfort -12.5 / -26.1 / -31.8 -> -10.0 / -15.0 / -16.7,
            # AER minus IDM-MOBIL's paired -14.8 / -17.0 / -20.1 -> -5.8 / -7.1 / -4.1;
            # docs/TRAINING.md "Shield dwell")
            "shield_dwell": 5,
            # the shield hands back to the plan only once the rule expert brakes no harder than
            # -0.3 and the switch costs at most 0.2 of comfort: the switches carried half the comfort
            # cost at high density (eval-only on runs/e6, seed bank 1, 32 eps: comfort -12.8 / -14.8
            # -> -9.5 / -10.9 at medium / high, AER paired -1.4 / +1.9 / +3.5; docs/TRAINING.md
            # "Shield release")
            "shield_release_brake": 0.3,
            "shield_release_switch": 0.2,
            # AR(1) candidate noise (rho 0.9) with the comfort term priced over the whole horizon
            # at weight 2 (white-noise candidates made that term rank their own jitter): eval-only
            # on runs/e8, AER minus IDM-MOBIL's paired, seed bank 1 (32 eps) -4.7 / -0.3 / +2.9 ->
            # +4.8 / +2.8 / +2.6, bank 2 (48 eps) +1.2 / -0.6 / +3.8 -> -1.7 / +0.3 / +7.0
            # (docs/TRAINING.md "Correlated noise")
            "noise_correlation": 0.9,
            "comfort_weight": 2.0,
            "comfort_steps": 0,
            "action_smoothing": [0.5, 0.5],
            # the plan's executed acceleration stays below the rule expert's + 0.4: it accelerated
            # at +0.8 until the brake trigger fired (onsets: rule -0.6 against executed +0.8, 8 per
            # medium episode); with the rule's heading look-ahead below, eval-only on runs/e10,
            # seed bank 1, 32 eps, AER minus IDM-MOBIL's paired -4.9 / -1.1 / +2.9 -> +7.3 / +0.8 /
            # +8.2, collisions 3 / 0 / 0 -> 0 / 0 / 0 (docs/TRAINING.md "Acceleration envelope")
            "accel_envelope": 0.4,
        },
        "router": {"hidden": 32},
        # the shield's lane keeping turns the heading back at half highway-env's gain (lane changes
        # keep it): its saturated snap-backs carried half the steering cost. Eval-only on the
        # stop-14 checkpoint, seed bank 1, 32 eps: comfort -12.4 / -14.8 / -17.7 -> -8.7 / -12.9 /
        # -13.7, AER paired +2.7 / -1.5 / +9.5; the main command with it (runs/e5): comfort 2.5-3.3
        # better, efficiency 2.6-3.9 lower (docs/TRAINING.md "Lane keeping with its own gains")
        # the rule expert also brakes for the leader of the lane the ego's heading carries it into
        # within 1 s: the low-density collisions of runs/e10 were plans steering at 33-35 m/s into
        # a lane with a car 10-13 m/s slower 15-20 m ahead (docs/TRAINING.md "Acceleration envelope")
        "rule": {"recentre_kp_heading": 2.5, "heading_lookahead": 1.0},
        # The world model trains on 40 000 exploring prefill steps (2 500 updates at the training
        # ratio; docs/WORLD_MODEL.md: about 3 000 updates give a usable cost model) and 8 000 more
        # before the planner relies on it (measured: with 250-400 updates it drove off the road).
        "training": {
            "prefill_steps": 40_000,
            "planner_start_steps": 48_000,
            "router_start_steps": 48_000,
            "imagine_starts": 256,  # a random quarter of the B x T = 1024 posteriors (halves an update)
            "cost_replay_fraction": 0.25,  # 4 of 16 windows around a collision / departure row
        },
    },
    "paper": {
        "world_model": {
            "deter": 256,
            "stoch_groups": 32,
            "stoch_classes": 16,
            "hidden": 256,
            "head_hidden": 256,
            "batch_size": 16,
            "seq_len": 64,
        },
        "expert": {"hidden": 256, "critic_hidden": 256},
        "planner": {
            "horizon": 15,
            "candidates": 2048,
            "iterations": 4,
            "elites": 128,
            "components": 4,
            "em_iters": 3,
        },
        "router": {"hidden": 128},
    },
}
