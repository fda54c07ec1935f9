"""Evaluate a ``wmrmoe train`` checkpoint: the same :class:`~wmrmoe_ray.core.agent.Agent` step.

A checkpoint directory holds RLlib's own state (pickles: load only trusted ones) and, beside it,
``wmrmoe_policy.pt``: the module's tensors plus the resolved method config as plain data, loaded
with ``torch.load(weights_only=True)``. Evaluation reads only the latter, so it needs no Ray.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import torch

from wmrmoe_ray.baselines.config import PLANNER_ALGOS
from wmrmoe_ray.core.experts import EXPERT_NAMES
from wmrmoe_ray.envs.config import CMDPConfig
from wmrmoe_ray.eval.policies import register_checkpoint_loader
from wmrmoe_ray.rllib.policy_file import (
    POLICY_FILE,
    checkpoint_payload,
    is_preloaded,
    load_policy_payload,
    payload_algo,
    resolve_checkpoint_dir,
)

# world-model keys an evaluation may change: they act on the predictions, not on any weight
WORLD_MODEL_EVAL_KEYS = ("cost_unweight", "termination_cost")


def build_agent(
    payload: dict[str, Any],
    planner: dict[str, Any] | None = None,
    rule: dict[str, Any] | None = None,
    safety: dict[str, Any] | None = None,
    world_model: dict[str, Any] | None = None,
) -> tuple[Any, Any, float]:
    """Parts and :class:`Agent` from a payload; returns ``(agent, method_cfg, lambda)``.

    ``planner``, ``rule`` and ``safety`` override the checkpoint's planner, rule-expert and rule
    safety layer settings (strictly validated): none has weights, so the horizon, budget ``d_H``,
    candidates, the rule expert's IDM/MOBIL parameters, or whether the safety layer acts may
    differ from training's; the execution settings (``core.config.EXECUTION_KEYS``: the planner's
    kernel) are this version's defaults unless ``planner`` sets them. ``world_model`` may set only
    :data:`WORLD_MODEL_EVAL_KEYS` (how the trained heads are read, e.g. ``cost_unweight``). A
    checkpoint saved before the safety layer left the planner is migrated (:meth:`MethodConfig.from_saved`).
    """
    from wmrmoe_ray.core.agent import Agent
    from wmrmoe_ray.core.config import MethodConfig, build_parts, without_execution_keys
    from wmrmoe_ray.core.safety import migrate_saved

    # how the plans are computed (planner.kernel) is this version's default, not the saved run's
    method = without_execution_keys(migrate_saved(dict(payload["method"])))
    bad = sorted(set(world_model or {}) - set(WORLD_MODEL_EVAL_KEYS))
    if bad:
        raise ValueError(
            f"world_model.{bad[0]}: an evaluation may change only world_model."
            f"{', world_model.'.join(WORLD_MODEL_EVAL_KEYS)} (the others are the trained weights' shape "
            "or training settings); drop it or train with --method-set world_model.<key>=..."
        )
    for section, override in (
        ("planner", planner),
        ("rule", rule),
        ("safety", safety),
        ("world_model", world_model),
    ):
        if override:
            method = {**method, section: {**method.get(section, {}), **override}}
    cfg = MethodConfig.from_dict(method)
    parts = build_parts(cfg)
    state = payload["state_dict"]
    for name, part in (
        ("world_model", parts.world_model),
        ("expert", parts.expert),
        ("router", parts.router),
    ):
        sub = {k[len(name) + 1 :]: v for k, v in state.items() if k.startswith(f"{name}.")}
        part.load_state_dict(sub, strict=True)
    lam = float(state.get("lagrange_lambda", torch.tensor(0.0)))
    return Agent(parts, cfg), cfg, lam


# per-episode means reported as policy_<name>
_TRACE_STATS = ("uncertainty", "feasible_frac", "shielded")
# the router weights, then each expert's share of the final elites (the router's distillation
# target y_raw), then these trace columns
_STAT_NAMES = tuple(f"w_{e}" for e in EXPERT_NAMES) + tuple(f"elite_{e}" for e in EXPERT_NAMES) + _TRACE_STATS
# each expert's first-iteration proposals: per episode, the mean over the steps it had candidates
# of their mean R, mean C and share within d_H (policy_first_return_rl, ...), and its mean share
# of the candidates (policy_budget_rl, ...): why an expert earns elites or does not
_PROPOSAL_STATS = (
    ("expert_return", "first_return"),
    ("expert_cost", "first_cost"),
    ("expert_feasible", "first_feasible"),
)


class CheckpointBatchPolicy:
    """A trained WM-RMoE checkpoint acting for a group of episodes: one batched plan per step.

    The group's randomness is one generator seeded by the checkpoint seed and the group's first
    episode seed, so a group's records depend only on its episodes (not on which worker ran it);
    a group of one is exactly :class:`CheckpointPolicy`.
    """

    def __init__(self, path: str, env_cfg: CMDPConfig, options: dict[str, Any]) -> None:
        options = dict(options or {})
        seed = int(options.pop("seed", 0))
        # act=actor: the latent SAC-Lag actor alone acts (its mode), no planner; for a safedreamer
        # checkpoint that is SafeDreamer's BSRP-Lag variant, for the method's its RL expert alone
        self.act_mode = str(options.pop("act", "plan"))
        if self.act_mode not in ("plan", "actor"):
            raise ValueError(f"act={self.act_mode!r}: choose act=plan (the planner, default) or act=actor")
        sections = {name: options.pop(name, {}) for name in ("planner", "rule", "safety", "world_model")}
        flat = [name for name, value in sections.items() if not isinstance(value, dict)]
        if options or flat:
            bad = sorted(options) or flat
            raise ValueError(
                f"checkpoint policies take the options 'seed', 'act', 'planner.<key>', 'rule.<key>', "
                f"'safety.<key>' and {', '.join(f'world_model.{k}' for k in WORLD_MODEL_EVAL_KEYS)} (e.g. "
                f"act=actor, planner.cost_budget=0.5, rule.kp_lateral=1.0, safety.layer=rule), got {bad}"
            )
        payload = load_policy_payload(resolve_checkpoint_dir(path))
        self.agent, self.cfg, self.lagrange_lambda = build_agent(payload, **sections)
        if self.act_mode == "actor" and self.cfg.safety.on:
            raise ValueError(
                "act=actor with the rule safety layer on: the layer judges the planner's plan cost, which "
                "the actor alone has none of; drop act=actor or --safety-layer rule."
            )
        self.env_config: dict[str, Any] = dict(payload.get("env_config") or {})  # what it trained on
        self.last_trace: dict[str, torch.Tensor] = {}  # the planner's trace of the last act()
        self._base_seed = seed
        self._gen = torch.Generator().manual_seed(seed)
        self._state: dict[str, torch.Tensor] = {}
        self._first = torch.ones(0, dtype=torch.bool)
        self._clear_stats(0)

    def reset(self, *, seeds: list[int], infos: list[dict[str, Any]]) -> None:
        k = len(seeds)
        self._gen = torch.Generator().manual_seed(self._base_seed * 1_000_003 + int(seeds[0]))
        self._state = self.agent.initial_state(k)
        self._first = torch.ones(k, dtype=torch.bool)
        self._clear_stats(k)

    def _clear_stats(self, k: int) -> None:
        """Per-episode sums of the reported trace statistics for ``k`` episodes."""
        self._sums = torch.zeros(k, len(_STAT_NAMES), dtype=torch.float64)
        self._n = torch.zeros(k, dtype=torch.float64)
        self._prop = torch.zeros(k, len(_PROPOSAL_STATS) + 1, len(EXPERT_NAMES), dtype=torch.float64)
        self._prop_n = torch.zeros(k, len(EXPERT_NAMES), dtype=torch.float64)

    def act(self, obs: np.ndarray, live: np.ndarray) -> np.ndarray:
        k = len(self._first)
        idx = torch.as_tensor(np.flatnonzero(live), dtype=torch.long)
        everyone = len(idx) == k
        state = self._state if everyone else {n: v.index_select(0, idx) for n, v in self._state.items()}
        action, new_state, trace = self.agent.step(
            state,
            torch.as_tensor(np.asarray(obs)[idx.numpy()], dtype=torch.float32),
            self._first[idx],
            lagrange_lambda=self.lagrange_lambda,
            generator=self._gen,
            mode="plan" if self.act_mode == "plan" else "actor",
        )
        if everyone:
            self._state = new_state
        else:
            for n, v in new_state.items():
                self._state[n] = self._state[n].index_copy(0, idx, v)
        self._first[idx] = False
        self.last_trace = trace
        out = np.zeros((k, action.shape[1]), dtype=np.float64)
        out[idx.numpy()] = action.numpy().astype(np.float64)
        if self.act_mode == "actor":  # no plan: no router weights or proposals to report
            return out
        columns = [trace[name][:, None] for name in _TRACE_STATS]
        step = torch.cat([trace["router_weights"], trace["elite_share"], *columns], dim=1).double()
        self._sums[idx] += step
        self._n[idx] += 1.0
        has = (trace["budget_share"] > 0).double()  # (k, K) steps where the expert proposed
        props = torch.stack([trace[name].double() * has for name, _ in _PROPOSAL_STATS], 1)
        self._prop[idx, :-1] += props
        self._prop[idx, -1] += trace["budget_share"].double()
        self._prop_n[idx] += has
        return out

    def episode_stats(self, index: int) -> dict[str, float]:
        n = float(self._n[index])
        if n <= 0:
            return {}
        stats = dict(zip(_STAT_NAMES, (self._sums[index] / n).tolist(), strict=True))
        for k, e in enumerate(EXPERT_NAMES):
            m = float(self._prop_n[index, k])
            for j, (_, name) in enumerate(_PROPOSAL_STATS):
                stats[f"{name}_{e}"] = float(self._prop[index, j, k]) / m if m > 0 else float("nan")
            stats[f"budget_{e}"] = float(self._prop[index, -1, k]) / n
        return stats


class CheckpointPolicy:
    """A trained WM-RMoE checkpoint as a single-env policy (planning at every step)."""

    def __init__(self, path: str, env_cfg: CMDPConfig, options: dict[str, Any]) -> None:
        self._batch = CheckpointBatchPolicy(path, env_cfg, options)
        self.agent, self.cfg = self._batch.agent, self._batch.cfg
        self.lagrange_lambda = self._batch.lagrange_lambda
        self.env_config = self._batch.env_config
        self._live = np.ones(1, dtype=bool)

    @property
    def last_trace(self) -> dict[str, torch.Tensor]:
        """The planner's trace of the last :meth:`act`."""
        return self._batch.last_trace

    def reset(self, *, seed: int, info: dict[str, Any]) -> None:
        self._batch.reset(seeds=[seed], infos=[info])

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self._batch.act(np.asarray(obs)[None], self._live)[0]

    def episode_stats(self) -> dict[str, float]:
        return self._batch.episode_stats(0)


def _is_checkpoint(path: str) -> bool:
    """A checkpoint of the method's algorithm (WM-RMoE, or a baseline made of its parts such as
    ``safedreamer``); an unreadable one is taken, so that loading it says what is wrong with it."""
    if not is_preloaded(path) and not (
        os.path.isdir(path) and os.path.isfile(os.path.join(resolve_checkpoint_dir(path), POLICY_FILE))
    ):
        return False
    payload = checkpoint_payload(path)
    return payload is None or payload_algo(payload) in PLANNER_ALGOS


register_checkpoint_loader(_is_checkpoint, CheckpointPolicy, CheckpointBatchPolicy)
