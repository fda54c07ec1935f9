"""Sweep files (``tune_configs/*.yaml``): strict schema, smoke budgets, cells.

A sweep is a set of *cells* (a grid over method/env settings, named ablations and seeds, or a
search over ``d_H``), each trained by one Tune trial and then evaluated by the harness at the
listed densities. ``kind: eval`` files evaluate given checkpoints instead of training.

Cell parameters are dotted paths: ``planner.horizon`` (a :class:`MethodConfig` key),
``env.density`` (a :class:`CMDPConfig` key), ``ablation`` (a name from :data:`ABLATIONS`) or
``algo`` (``wmrmoe``, the default, or a baseline of ``wmrmoe train --algo``: ``safedreamer`` is the
method's config with its overlay; ``sac`` and ``sac-lag`` take their own config at the sweep's
preset, and method keys other than ``training.seed`` are refused for them).
``training.seed`` is the seed axis: tables report mean +- std over it.

A ``kind: eval`` file with a grid or a search evaluates every listed checkpoint under each cell's
settings, passed as policy options (``planner.cost_budget``: the d_H front of trained checkpoints);
each checkpoint then counts as one training seed of every cell. A sweep whose ``objective`` chooses
a setting evaluates on a validation bank (``budget.seed_bank`` >= 1): bank 0 is the test bank.
"""

from __future__ import annotations

import itertools
import os
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import yaml

from wmrmoe_ray.baselines.config import ALGOS, PLANNER_ALGOS, baseline_config, method_overlay
from wmrmoe_ray.core.config import MethodConfig
from wmrmoe_ray.core.strict_config import ConfigError, check_range, deep_merge, from_mapping, to_dict
from wmrmoe_ray.envs.config import CMDPConfig, density_factor
from wmrmoe_ray.eval.seeds import MAX_BANK

ABLATIONS: dict[str, dict[str, Any]] = {
    # paper Table "Ablation Study on MoE Components"
    "full": {},
    "no_router": {"planner": {"uniform_router": True}},
    "no_rl_expert": {"planner": {"use_rl_expert": False}},
    "no_gmm_expert": {"planner": {"use_memory_expert": False}},
    "no_rule_expert": {"planner": {"use_rule_expert": False}},
    # one-Gaussian CEM in place of GMM-CCEM (paper Fig. "WM_horizon"; the planner's plain_cem)
    "plain_cem": {"planner": {"plain_cem": True}},
}
SEED_KEY = "training.seed"
ALGO_KEY = "algo"


@dataclass(frozen=True)
class Budget:
    stop_env_steps: int = 300_000  # per trial
    eval_episodes: int = 100  # per density per trial
    densities: tuple[str, ...] = ("low", "medium", "high")
    seed_bank: int = 0  # evaluation seed bank: 0 the test bank, 1.. validation banks
    checkpoint_every: int = 10  # training iterations between trial checkpoints
    # ... and at most this many seconds between them (0: iterations only): a stopped sweep
    # continues from a trial's last checkpoint, so this bounds the training a stop throws away
    checkpoint_every_s: float = 300.0

    def checkpoint_due(self, iteration: int, seconds_since: float) -> bool:
        """Whether a trial saves a checkpoint after ``iteration``, ``seconds_since`` its last one."""
        by_time = self.checkpoint_every_s > 0 and seconds_since >= self.checkpoint_every_s
        return iteration % self.checkpoint_every == 0 or by_time

    def validate(self) -> None:
        check_range("budget.stop_env_steps", self.stop_env_steps, 1)
        check_range("budget.eval_episodes", self.eval_episodes, 0)
        check_range("budget.checkpoint_every", self.checkpoint_every, 1)
        check_range("budget.seed_bank", self.seed_bank, 0, MAX_BANK)
        check_range("budget.checkpoint_every_s", self.checkpoint_every_s, 0.0)
        if not self.densities:
            raise ConfigError("budget.densities is empty; list e.g. [low, medium, high].")
        for d in self.densities:
            density_factor(d)


@dataclass(frozen=True)
class Runners:
    num_env_runners: int = 1
    num_envs_per_runner: int = 1
    rollout_fragment_length: int = 50
    rollout_resource: str = ""  # custom resource each env runner needs (pins runners to nodes)

    def validate(self) -> None:
        check_range("runners.num_env_runners", self.num_env_runners, 0, 256)
        check_range("runners.num_envs_per_runner", self.num_envs_per_runner, 1, 256)
        check_range("runners.rollout_fragment_length", self.rollout_fragment_length, 1)


@dataclass(frozen=True)
class Search:
    """Random search over one parameter (``d_H`` tuning)."""

    param: str = "planner.cost_budget"
    low: float = 0.0
    high: float = 1.0
    log: bool = False
    num_samples: int = 8
    seed: int = 0

    def validate(self) -> None:
        if self.low > self.high:
            raise ConfigError(f"search low={self.low} > high={self.high}; swap them.")
        if self.log and self.low <= 0:
            raise ConfigError("search.log needs low > 0.")
        check_range("search.num_samples", self.num_samples, 1, 10_000)


@dataclass(frozen=True)
class Criterion:
    """A pass/fail check on a cell's aggregate, reported (never used to filter results)."""

    metric: Literal["SR", "AER", "AEC", "AS", "ATD"] = "SR"
    op: Literal[">=", "<=", ">", "<"] = ">="
    value: float = 0.0
    density: str = "medium"
    cell: str = ""  # "" = every cell; else a cell label such as "ablation=full"

    def holds(self, x: float) -> bool:
        return {">=": x >= self.value, "<=": x <= self.value, ">": x > self.value, "<": x < self.value}[
            self.op
        ]


@dataclass(frozen=True)
class Objective:
    """Best cell = maximise ``metric`` at ``density`` subject to ``constraint``."""

    metric: Literal["SR", "AER", "AEC", "AS", "ATD"] = "AER"
    density: str = "medium"
    constraint: Criterion = field(default_factory=lambda: Criterion("SR", ">=", 95.0, "medium"))


@dataclass(frozen=True)
class SweepSpec:
    name: str
    description: str
    success: str  # the success criteria in words (paper reference)
    kind: Literal["train", "eval"] = "train"
    preset: str = "cpu"
    env: dict[str, Any] = field(default_factory=dict)
    method: dict[str, Any] = field(default_factory=dict)
    runners: Runners = field(default_factory=Runners)
    budget: Budget = field(default_factory=Budget)
    grid: dict[str, list[Any]] = field(default_factory=dict)
    search: Search | None = None
    objective: Objective | None = None
    criteria: tuple[Criterion, ...] = ()
    reference: str = ""  # a cell's label (e.g. "ablation=full"): the others' differences, paired
    checkpoints: tuple[str, ...] = ()  # kind: eval
    max_concurrent_trials: int = 0  # 0: as many as the cluster's resources allow
    smoke: dict[str, Any] = field(default_factory=dict)  # overrides applied by --smoke

    def validate(self) -> None:
        if not self.name.replace("_", "").replace("-", "").isalnum():
            raise ConfigError(f"name={self.name!r}: use letters, digits, - and _.")
        self.runners.validate()
        self.budget.validate()
        if self.search is not None:
            self.search.validate()
        if self.kind == "eval":
            if not self.checkpoints:
                raise ConfigError("kind: eval needs `checkpoints:` (a list of checkpoint directories).")
            self._check_eval_keys()
        if self.objective is not None and self.budget.seed_bank == 0:
            raise ConfigError(
                "this sweep's objective chooses a setting, and budget.seed_bank is 0, the test bank: "
                "choose on a validation bank (budget.seed_bank: 1) and judge the choice on bank 0 after."
            )
        for key, values in self.grid.items():
            if not isinstance(values, list) or not values:
                raise ConfigError(f"grid.{key} must be a non-empty list, got {values!r}.")
            if key == "ablation":
                unknown = [v for v in values if v not in ABLATIONS]
                if unknown:
                    raise ConfigError(f"grid.ablation: unknown {unknown}; choose from {sorted(ABLATIONS)}.")
            if key == ALGO_KEY:
                unknown = [v for v in values if v not in ALGOS]
                if unknown:
                    raise ConfigError(f"grid.algo: unknown {unknown}; choose from {', '.join(ALGOS)}.")
        labels = [cell_label(c) for c in (self.eval_cells() if self.kind == "eval" else self.cells())]
        if self.reference and self.reference not in labels:
            raise ConfigError(
                f"reference {self.reference!r} is not a cell of this sweep; choose one of "
                f"{sorted(set(labels))}."
            )
        if self.max_concurrent_trials < 0:
            raise ConfigError("max_concurrent_trials must be >= 0.")
        # every cell must build: the method and env configs are strict
        for cell in self.cells():
            cell_configs(self, cell)

    def _check_eval_keys(self) -> None:
        """An eval sweep's cells are policy options: no training settings, seeds, algos or env keys."""
        keys = list(self.grid) + ([self.search.param] if self.search else [])
        for key in keys:
            if key in (SEED_KEY, ALGO_KEY, "ablation") or key.startswith(("env.", "training.")):
                raise ConfigError(
                    f"kind: eval varies what a trained checkpoint plans with (e.g. planner.cost_budget); "
                    f"{key} is fixed by training: list checkpoints trained with it, or use kind: train."
                )

    # -- cells -----------------------------------------------------------------------------
    def _grid_cells(self) -> list[dict[str, Any]]:
        keys = list(self.grid)
        cells = [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*self.grid.values())]
        return cells or [{}]

    def cells(self) -> list[dict[str, Any]]:
        """The grid's cells (the search's end points stand in for its samples)."""
        cells = self._grid_cells()
        if self.search is not None:
            cells = [{**c, self.search.param: v} for c in cells for v in (self.search.low, self.search.high)]
        return cells

    def eval_cells(self) -> list[dict[str, Any]]:
        """An eval sweep's cells: the grid's, each with the search's ``num_samples`` values drawn
        from ``search.seed`` (the same values in every run of the file), one uniformly within each
        of ``num_samples`` equal slices of the range (of its log with ``log``: stratified, so a
        front of few budgets spans the range), in increasing order."""
        cells = self._grid_cells()
        if self.search is None:
            return cells
        s = self.search
        u = (np.arange(s.num_samples) + np.random.default_rng(s.seed).random(s.num_samples)) / s.num_samples
        if s.log:
            values = np.exp(np.log(s.low) + u * (np.log(s.high) - np.log(s.low)))
        else:
            values = s.low + u * (s.high - s.low)
        return [{**c, s.param: round(float(v), 4)} for c in cells for v in values]


def cell_algo(cell: dict[str, Any]) -> str:
    """What a cell trains: ``wmrmoe`` unless its ``algo`` names a baseline."""
    return str(cell.get(ALGO_KEY, "wmrmoe"))


def cell_configs(spec: SweepSpec, cell: dict[str, Any]) -> tuple[Any, CMDPConfig]:
    """The method (or the baseline's) and env configs of one cell (strict; raises ConfigError
    naming the key)."""
    algo = cell_algo(cell)
    planner_algo = algo in PLANNER_ALGOS  # the method's config, with the algo's overlay first
    method = deep_merge(method_overlay(algo), spec.method) if planner_algo else {}
    env = dict(spec.env)
    for key, value in cell.items():
        if key == ALGO_KEY:
            continue
        if not planner_algo and not key.startswith("env.") and key != SEED_KEY:
            raise ConfigError(
                f"cell {cell_label(cell)!r}: {key} is a WM-RMoE setting; a baseline's cell takes "
                f"only {SEED_KEY} and env.* keys."
            )
        if key == "ablation":
            method = deep_merge(method, ABLATIONS[value])
        elif key.startswith("env."):
            env[key[4:]] = value
        else:
            method = deep_merge(method, _nest(key, value))
    if not planner_algo:
        return baseline_config(algo, spec.preset, method), CMDPConfig.from_dict(env)
    return MethodConfig.from_preset(spec.preset, method), CMDPConfig.from_dict(env)


def cell_options(cell: dict[str, Any]) -> dict[str, Any]:
    """An eval cell's dotted keys as nested policy options (``planner.cost_budget=0.2`` ->
    ``{"planner": {"cost_budget": 0.2}}``)."""
    options: dict[str, Any] = {}
    for key, value in cell.items():
        options = deep_merge(options, _nest(key, value))
    return options


def cell_label(cell: dict[str, Any]) -> str:
    parts = [f"{k}={v}" for k, v in cell.items() if k != SEED_KEY]
    return ", ".join(parts) if parts else "all"


def _nest(path: str, value: Any) -> dict[str, Any]:
    out: Any = value
    for part in reversed(path.split(".")):
        out = {part: out}
    return out


def load_spec(
    path: str | os.PathLike[str], *, smoke: bool = False, overrides: dict[str, Any] | None = None
) -> SweepSpec:
    """Load and validate a sweep file; ``smoke`` merges its ``smoke:`` overrides, then ``overrides``."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ConfigError(f"sweep file {path!r} does not exist.")
    try:
        with open(path) as fh:
            data = yaml.safe_load(fh) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc}).") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a sweep file is a mapping (name, description, ...).")
    if smoke:
        smoke_over = data.get("smoke") or {}
        if not isinstance(smoke_over, dict):
            raise ConfigError(f"{path}: smoke: must be a mapping of overrides.")
        data = deep_merge(data, smoke_over)
    data = deep_merge(data, overrides or {})
    try:
        spec = from_mapping(SweepSpec, data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return spec


def spec_dict(spec: SweepSpec) -> dict[str, Any]:
    return to_dict(spec)
