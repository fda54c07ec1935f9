"""Settings of the baselines that ``wmrmoe train --algo NAME`` trains (no Ray, no torch).

Each baseline has one frozen config with the same strictness as the method's
(:mod:`wmrmoe_ray.core.strict_config`): ``--method-set sac.actor_lr=1e-4`` sets a key, an unknown
key or an out-of-range value is an error naming the fix. Presets give the sizes: ``debug`` for the
tests, ``cpu`` for this 2-core machine, ``paper`` for the sizes of SAC's paper (Haarnoja et al.
2018: 256 x 256 networks, one update of 256 transitions per env step).
"""

from __future__ import annotations

import difflib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from wmrmoe_ray.core.strict_config import (
    ConfigError,
    check_range,
    deep_merge,
    from_mapping,
    to_dict,
)

# `wmrmoe train --algo`: wmrmoe is the method, the rest baselines
ALGOS = ("wmrmoe", "safedreamer", "sac", "sac-lag", "cvpo", "dreamerv3")
BASELINES = tuple(a for a in ALGOS if a != "wmrmoe")
# trained by the method's own RLlib algorithm with a method config (a preset's, with an overlay)
PLANNER_ALGOS = ("wmrmoe", "safedreamer")
RLLIB_BASELINES = ("sac", "sac-lag", "cvpo", "dreamerv3")  # RLlib's algorithms, with their own configs

# SafeDreamer's OSRP-Lag (Huang et al. 2024) on our world model: a single-Gaussian constrained CEM
# whose candidates come from the CEM Gaussian (the previous decision's, shifted; N(0, init_std) at
# an episode's start: the memory expert with one component) and, at SafeDreamer's planner default
# mixture_coef 0.05, from the Lagrangian actor (the RL expert), with the same feasible-elite
# selection and lowest-cost fallback; no router, no rule expert, and a uniform-random prefill
# (SafeDreamer has no rule policy to start from); its budget d_H stays at 1.5, the one its seeds
# were trained with before the method's moved to 0.23 (decision 0003; docs/BASELINES.md)
SAFEDREAMER_OVERLAY: dict[str, dict[str, Any]] = {
    "planner": {
        "cost_budget": 1.5,
        "plain_cem": True,
        "use_memory_expert": True,
        "use_rule_expert": False,
        "uniform_router": True,
        "fixed_weights": [0.05, 0.95, 0.0],
    },
    "training": {"prefill_policy": "random"},
}


def method_overlay(algo: str) -> dict[str, Any]:
    """The method-config overrides that make ``algo`` (one of :data:`PLANNER_ALGOS`) from a preset."""
    return {"safedreamer": SAFEDREAMER_OVERLAY}.get(algo, {})


@dataclass(frozen=True)
class SACSettings:
    """RLlib's SAC (new API stack), configured: these keys map onto ``SACConfig.training`` and
    ``DefaultModelConfig``. RLlib's defaults are kept for everything not named here (twin Q,
    Huber critic loss, target entropy ``-dim(A)``, prioritized episode replay with alpha 0.6 and
    beta 0.4, squashed Gaussian policy)."""

    hidden: tuple[int, ...] = (256, 256)  # units of the policy's and each Q network's MLP
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    alpha_lr: float = 3e-4
    initial_alpha: float = 1.0
    gamma: float = 0.99
    tau: float = 0.005  # Polyak rate of the target Q networks
    n_step: int = 1  # n-step returns (RLlib's n_step)
    batch_size: int = 256  # transitions per update
    # updates per sampled env step (RLlib's training_intensity = updates_per_step * batch_size,
    # replayed transitions per sampled one)
    updates_per_step: float = 1.0
    learning_starts: int = 5_000  # env steps sampled before the first update
    replay_capacity: int = 1_000_000  # transitions kept

    def validate(self) -> None:
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ConfigError(f"sac.hidden={list(self.hidden)}: give one or more layer widths >= 1.")
        for name in ("actor_lr", "critic_lr", "alpha_lr", "initial_alpha"):
            check_range(f"sac.{name}", getattr(self, name), 0.0, lo_open=True)
        check_range("sac.gamma", self.gamma, 0.0, 1.0, hi_open=True)
        check_range("sac.tau", self.tau, 0.0, 1.0, lo_open=True)
        check_range("sac.n_step", self.n_step, 1, 100)
        check_range("sac.batch_size", self.batch_size, 1)
        check_range("sac.updates_per_step", self.updates_per_step, 0.0, 64.0, lo_open=True)
        check_range("sac.learning_starts", self.learning_starts, 0)
        check_range("sac.replay_capacity", self.replay_capacity, 1)

    @property
    def training_intensity(self) -> float:
        return self.updates_per_step * self.batch_size


@dataclass(frozen=True)
class BaselineTraining:
    seed: int = 0  # the training seed (RLlib's seed; --seed)

    def validate(self) -> None:
        check_range("training.seed", self.seed, 0)


@dataclass(frozen=True)
class SACBaselineConfig:
    """``--algo sac``."""

    sac: SACSettings = field(default_factory=SACSettings)
    training: BaselineTraining = field(default_factory=BaselineTraining)

    def validate(self) -> None:
        self.sac.validate()
        self.training.validate()

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)


@dataclass(frozen=True)
class LagrangeSettings:
    """The multiplier of SAC-Lag, from the real episodes' cost against ``cost_limit``
    (:class:`wmrmoe_ray.baselines.lagrange.PIDLagrange`): with ``kp = kd = 0`` it is projected
    dual ascent with step ``ki`` (OmniSafe's ``Lagrange``), otherwise the PID Lagrangian of Stooke
    et al. 2020 (OmniSafe's ``PIDLagrangian``)."""

    # per-episode cost (the sum of the env's per-step cost, what AEC reports) the policy may spend;
    # IDM-MOBIL spends 0.2 / 0.5 / 2.6 at low / medium / high density (runs of 100 episodes).
    # Not tuned: a first value between IDM-MOBIL's medium and high
    cost_limit: float = 2.0
    init: float = 0.0  # lambda_0
    ki: float = 0.01  # integral gain: lambda per unit of cost above the limit, per iteration
    kp: float = 0.0  # proportional gain (0: plain dual ascent)
    kd: float = 0.0  # derivative gain on the rise of the cost
    ema: float = 0.9  # smoothing of the cost the derivative term reads (OmniSafe's pid_d_delay role)
    max_value: float = 100.0  # projection cap on lambda

    def validate(self) -> None:
        check_range("lagrange.cost_limit", self.cost_limit, 0.0)
        for name in ("ki", "kp", "kd"):
            check_range(f"lagrange.{name}", getattr(self, name), 0.0)
        check_range("lagrange.ema", self.ema, 0.0, 1.0, hi_open=True)
        check_range("lagrange.max_value", self.max_value, 0.0, lo_open=True)
        check_range("lagrange.init", self.init, 0.0, self.max_value)


@dataclass(frozen=True)
class SACLagBaselineConfig:
    """``--algo sac-lag``: SAC with a cost critic and a Lagrange multiplier on the episode cost."""

    sac: SACSettings = field(default_factory=SACSettings)
    lagrange: LagrangeSettings = field(default_factory=LagrangeSettings)
    training: BaselineTraining = field(default_factory=BaselineTraining)

    def validate(self) -> None:
        self.sac.validate()
        self.lagrange.validate()
        self.training.validate()
        if self.sac.n_step != 1:
            raise ConfigError(
                f"sac.n_step={self.sac.n_step}: sac-lag reads each transition's cost from its step's "
                "info, so it learns from one-step transitions only; set sac.n_step=1."
            )

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)


@dataclass(frozen=True)
class CVPOSettings:
    """CVPO's E-step and M-step (:mod:`wmrmoe_ray.baselines.cvpo`). Defaults after FSRL's CVPO
    where it has one (its E-step KL 0.02 is raised here: one gradient step per batch, not five)."""

    samples: int = 16  # K actions drawn from the old (target) policy per state for the E-step
    e_kl: float = 0.1  # eps: KL(q || pi_old) bound of the E-step
    m_kl_mu: float = 0.01  # eps_mu: the M-step's trust region on the mean
    m_kl_sigma: float = 1e-4  # eps_sigma: on the standard deviation
    alpha_lr: float = 100.0  # step of the trust-region multipliers per unit of KL over its bound
    alpha_init: float = 10.0
    # the episode cost limit (AEC's unit), turned into a cost-value limit for the E-step by
    # qc_limit_from_episode_cost over episode_steps steps
    cost_limit: float = 2.0
    episode_steps: int = 200  # the env's 20 s at 10 Hz

    def validate(self) -> None:
        check_range("cvpo.samples", self.samples, 2, 1024)
        for name in ("e_kl", "m_kl_mu", "m_kl_sigma", "alpha_lr"):
            check_range(f"cvpo.{name}", getattr(self, name), 0.0, lo_open=True)
        check_range("cvpo.alpha_init", self.alpha_init, 0.0)
        check_range("cvpo.cost_limit", self.cost_limit, 0.0)
        check_range("cvpo.episode_steps", self.episode_steps, 1)


@dataclass(frozen=True)
class CVPOBaselineConfig:
    """``--algo cvpo``: the critics and replay of SAC-Lag's module, the policy by CVPO's two steps."""

    sac: SACSettings = field(default_factory=SACSettings)
    cvpo: CVPOSettings = field(default_factory=CVPOSettings)
    training: BaselineTraining = field(default_factory=BaselineTraining)

    def validate(self) -> None:
        self.sac.validate()
        self.cvpo.validate()
        self.training.validate()
        if self.sac.n_step != 1:
            raise ConfigError(f"sac.n_step={self.sac.n_step}: cvpo learns from one-step transitions; set 1.")

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)


@dataclass(frozen=True)
class DreamerV3Settings:
    """RLlib's DreamerV3 (torch), configured: these keys map onto ``DreamerV3Config.training``;
    RLlib's defaults are kept for the rest (its learning rates, gamma 0.997, the imagination
    horizon 15, its replay)."""

    model_size: Literal["nano", "micro", "mini", "XXS", "XS", "S", "M", "L", "XL"] = "XS"
    training_ratio: float = 1024.0  # replayed steps (B x T per update) per sampled env step
    batch_size_B: int = 16
    batch_length_T: int = 64

    def validate(self) -> None:
        check_range("dreamerv3.training_ratio", self.training_ratio, 0.0, lo_open=True)
        check_range("dreamerv3.batch_size_B", self.batch_size_B, 1)
        check_range("dreamerv3.batch_length_T", self.batch_length_T, 2)


@dataclass(frozen=True)
class DreamerV3BaselineConfig:
    """``--algo dreamerv3``."""

    dreamerv3: DreamerV3Settings = field(default_factory=DreamerV3Settings)
    training: BaselineTraining = field(default_factory=BaselineTraining)

    def validate(self) -> None:
        self.dreamerv3.validate()
        self.training.validate()

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)


_CONFIGS: dict[str, type] = {
    "dreamerv3": DreamerV3BaselineConfig,
    "sac": SACBaselineConfig,
    "sac-lag": SACLagBaselineConfig,
    "cvpo": CVPOBaselineConfig,
}

# sizes per preset; everything else is SACSettings' defaults (RLlib's and the SAC paper's)
_PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "sac": {
        # a few hundred env steps in the tests: tiny networks, learning from the first iterations
        "debug": {
            "sac": {"hidden": [32, 32], "batch_size": 32, "learning_starts": 100, "updates_per_step": 0.25}
        },
        # this machine: the paper's networks at a quarter of its update rate (one update of 256 per 4
        # env steps), so the main command's 110 000 steps train in the time of the method's run
        "cpu": {"sac": {"updates_per_step": 0.25, "replay_capacity": 300_000}},
        "paper": {},
    }
}
_PRESETS["sac-lag"] = _PRESETS["sac"]  # the same sizes; the multiplier's settings are its own
_PRESETS["dreamerv3"] = {
    "debug": {
        "dreamerv3": {"model_size": "nano", "training_ratio": 32, "batch_size_B": 4, "batch_length_T": 16}
    },
    # not timed yet at the main command's budget: about 3 400 updates of B x T = 1 024 steps
    "cpu": {"dreamerv3": {"model_size": "micro", "training_ratio": 32}},
    "paper": {},  # DreamerV3's XS at its default training ratio 1 024
}
_PRESETS["cvpo"] = {**_PRESETS["sac"], "debug": {**_PRESETS["sac"]["debug"], "cvpo": {"samples": 4}}}


def baseline_config(algo: str, preset: str, overrides: Mapping[str, Any] | None = None) -> Any:
    """The config of baseline ``algo`` at ``preset`` with nested ``overrides``; ConfigError naming
    the fix for an unknown algo, preset or key."""
    if algo not in _CONFIGS:
        near = difflib.get_close_matches(algo, list(ALGOS), n=1, cutoff=0.4)
        hint = f" Did you mean {near[0]!r}?" if near else ""
        raise ConfigError(f"unknown --algo {algo!r}; choose one of {', '.join(ALGOS)}.{hint}")
    presets = _PRESETS[algo]
    if preset not in presets:
        raise ConfigError(f"--algo {algo}: unknown preset {preset!r}; choose one of {', '.join(presets)}.")
    return from_mapping(_CONFIGS[algo], deep_merge(presets[preset], overrides or {}))


def baseline_from_saved(algo: str, data: Mapping[str, Any]) -> Any:
    """The config saved with a run or a policy file (``to_dict`` form)."""
    return from_mapping(_CONFIGS[algo], data)
