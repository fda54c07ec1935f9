"""The method's whole configuration and its named presets (DESIGN sec. 6).

:class:`MethodConfig` aggregates every component's frozen config plus the training knobs that the
RLlib learner and env runners read. :meth:`MethodConfig.from_preset` is strict: an unknown key
(at any depth) is an error naming the nearest valid key, a bad value an error that says the allowed
range (``strict_config``).

Presets:

- ``debug``: tiny sizes, runs end to end in seconds; for tests.
- ``cpu``: the paper's method at this machine's scale (H = 15, N = 512, I = 2, M = 4; small
  networks); the default of ``wmrmoe train``. It differs from ``paper`` in sizes only.
- ``paper``: the paper's scale (H = 15, thousands of candidates) for GPU machines and clusters.

No preset switches the rule safety layer on (``safety.layer``, :mod:`wmrmoe_ray.core.safety`): it
is not the method.
"""

from __future__ import annotations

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
from wmrmoe_ray.core.safety import SafetyLayerConfig, migrate_saved, moved_key_hint
from wmrmoe_ray.core.strict_config import ConfigError, check_range, deep_merge, from_mapping, to_dict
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
    # "explore": share of the bursts that draw a fresh uniform action in [-1, 1]^2 every step (the
    # whole action box, weaving and bang-bang included: what an untrained actor tries in imagination)
    prefill_random_bursts: float = 0.0
    prefill_aggressive_prob: float = 0.5  # "explore": episodes driven by an aggressive rule expert
    prefill_aggressive_v0: float = 36.0  # [m/s] its desired speed
    prefill_aggressive_headway: float = 0.4  # [s] its time headway
    planner_start_steps: int = 10_000  # env steps before the planner acts (world model warm by then)
    # replayed steps per env step sampled from the planner's start on (0: training_ratio); more
    # updates per planned step let the model learn the planner's own states sooner (docs/decisions/0011)
    planner_training_ratio: float = 0.0
    explore_noise: float = 0.0  # std of Gaussian noise on the planned action while training
    # J_c of the dual step (lagrange.py): "critic" the cost critic's mean value on the imagination
    # start states (the paper's E[v_c(s_k)] over replayed states), "episode_starts" its mean value
    # on the replayed episodes' first states (J_c of the actor from the initial-state distribution),
    # "episodes" the real episodes' discounted cost (of what was executed)
    lagrange_source: Literal["critic", "episode_starts", "episodes"] = "critic"
    lagrange_every: int = 1  # learner updates per dual step on lambda
    target_every: int = 1  # learner updates per EMA step of the slow critics
    router_start_steps: int = 10_000  # env steps before router distillation (needs planner traces)
    # learner updates in a row with a non-finite loss (each skipped, nothing applied) before training
    # stops with the loss named
    max_nonfinite_updates: int = 25
    imagine_starts: int = 0  # posterior states the expert imagines from per update (0: all B * T)
    # cost-prioritised replay (rllib/replay.py): this share of each batch's windows holds a row
    # whose cost is >= cost_replay_threshold (collisions and departures cost 5)
    cost_replay_fraction: float = 0.0
    cost_replay_threshold: float = 1.0
    # recency-mixed replay (rllib/replay.py): this share of each batch's windows lies inside the
    # newest recent_replay_steps rows (the current policy's data; docs/decisions/0010)
    recent_replay_fraction: float = 0.0
    recent_replay_steps: int = 10_000
    seed: int = 0

    def target_updates(self, env_steps: int, replayed_per_update: int) -> int:
        """Learner updates owed after ``env_steps`` sampled: ``training_ratio`` replayed steps per env
        step up to the planner's start, ``planner_training_ratio`` (if set) per env step after it."""
        if not self.planner_training_ratio:
            return int(self.training_ratio * env_steps / replayed_per_update)
        late = self.planner_training_ratio
        early_steps = min(env_steps, self.planner_start_steps)
        replayed = self.training_ratio * early_steps + late * (env_steps - early_steps)
        return int(replayed / replayed_per_update)

    def validate(self) -> None:
        check_range("training.replay_capacity", self.replay_capacity, 1)
        check_range("training.training_ratio", self.training_ratio, 0.0, lo_open=True)
        check_range("training.planner_training_ratio", self.planner_training_ratio, 0.0)
        check_range("training.prefill_steps", self.prefill_steps, 0)
        check_range("training.prefill_noise", self.prefill_noise, 0.0, 2.0)
        check_range("training.prefill_burst_prob", self.prefill_burst_prob, 0.0, 1.0)
        check_range("training.prefill_random_bursts", self.prefill_random_bursts, 0.0, 1.0)
        lo, hi = self.prefill_burst_len
        if not 1 <= lo <= hi:
            raise ConfigError(f"training.prefill_burst_len={[lo, hi]} must be [low >= 1, high >= low].")
        check_range("training.prefill_burst_steer", self.prefill_burst_steer, 0.0, 1.0)
        check_range("training.prefill_aggressive_prob", self.prefill_aggressive_prob, 0.0, 1.0)
        check_range("training.max_nonfinite_updates", self.max_nonfinite_updates, 1)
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
        check_range("training.recent_replay_fraction", self.recent_replay_fraction, 0.0, 1.0)
        check_range("training.recent_replay_steps", self.recent_replay_steps, 1)
        if self.cost_replay_fraction + self.recent_replay_fraction > 1.0:
            raise ConfigError(
                f"training.cost_replay_fraction={self.cost_replay_fraction} plus "
                f"training.recent_replay_fraction={self.recent_replay_fraction} exceeds 1: the two shares "
                "of a batch cannot overlap; lower one."
            )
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
    # hand rules around the planner's action: not the method, off in every preset (core/safety.py)
    safety: SafetyLayerConfig = field(default_factory=SafetyLayerConfig)

    def validate(self) -> None:
        for part in (self.world_model, self.expert, self.lagrange, self.planner, self.router, self.rule):
            part.validate()
        self.training.validate()
        self.safety.validate()
        if self.safety.on and not self.planner.use_rule_expert:
            raise ConfigError(
                "safety.layer='rule' runs the IDM-MOBIL expert around the plan, but "
                "planner.use_rule_expert=false asks for the method without it (the 'w/o Rule Expert' "
                "ablation): the two contradict; set safety.layer=off, or use_rule_expert=true."
            )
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
        for section, body in (data or {}).items():
            for key in body if isinstance(body, Mapping) else ():
                hint = moved_key_hint(section, key)
                if hint is not None:
                    raise ConfigError(hint)
        return from_mapping(MethodConfig, data)

    @staticmethod
    def from_saved(data: Mapping[str, Any]) -> MethodConfig:
        """A config saved by any version (checkpoints, runs): older layouts are migrated first
        (the shield's planner keys -> the ``safety`` section, :func:`core.safety.migrate_saved`)."""
        return MethodConfig.from_dict(migrate_saved(dict(data)))

    @staticmethod
    def from_preset(name: str, overrides: Mapping[str, Any] | None = None) -> MethodConfig:
        """Preset ``name`` (``debug``, ``cpu``, ``paper``) with nested ``overrides`` merged in."""
        if name not in PRESETS:
            near = difflib.get_close_matches(name, list(PRESETS), n=1, cutoff=0.4)
            hint = f" Did you mean {near[0]!r}?" if near else ""
            raise ConfigError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}.{hint}")
        return MethodConfig.from_dict(deep_merge(PRESETS[name], overrides or {}))

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)

    def replace(self, **changes: Any) -> MethodConfig:
        return MethodConfig.from_dict(deep_merge(self.to_dict(), changes))


# settings of how the method computes, not of what it learns or plans: a resume may change them, and
# an evaluation takes this version's defaults for them over a checkpoint's saved values
EXECUTION_KEYS = (("planner", "kernel"),)  # the same plans to float32 rounding (docs/PLANNER.md "Kernels")


def without_execution_keys(method: Mapping[str, Any]) -> dict[str, Any]:
    """A copy of the nested config ``method`` without :data:`EXECUTION_KEYS`."""
    out = {k: dict(v) if isinstance(v, Mapping) else v for k, v in method.items()}
    for section, key in EXECUTION_KEYS:
        if isinstance(out.get(section), dict):
            out[section].pop(key, None)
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
    # the paper's method at this machine's scale: sizes only differ from "paper" (docs/decisions/0006)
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
        "planner": {"horizon": 15, "candidates": 512, "iterations": 2, "elites": 64, "components": 4},
        "router": {"hidden": 32},
        # the world model learns from an exploring prefill before the planner acts (docs/decisions/0001)
        "training": {
            "prefill_steps": 40_000,
            "planner_start_steps": 48_000,
            "router_start_steps": 48_000,
            "imagine_starts": 256,  # a random quarter of the B x T = 1024 posteriors (halves an update)
            "cost_replay_fraction": 0.25,  # windows around collisions (docs/decisions/0002)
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
        # the same deviation from the paper as the cpu preset (docs/decisions/0002)
        "training": {"cost_replay_fraction": 0.25},
    },
}
