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

from wmrmoe_ray.envs.config import CMDPConfig
from wmrmoe_ray.eval.policies import register_checkpoint_loader
from wmrmoe_ray.rllib.policy_file import POLICY_FILE, load_policy_payload


def build_agent(payload: dict[str, Any]) -> tuple[Any, Any, float]:
    """Parts and :class:`Agent` from a payload; returns ``(agent, method_cfg, lambda)``."""
    from wmrmoe_ray.core.agent import Agent
    from wmrmoe_ray.core.config import MethodConfig, build_parts

    cfg = MethodConfig.from_dict(payload["method"])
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


class CheckpointPolicy:
    """A trained WM-RMoE checkpoint as a single-env policy (planning at every step)."""

    def __init__(self, path: str, env_cfg: CMDPConfig, options: dict[str, Any]) -> None:
        payload = load_policy_payload(resolve_checkpoint_dir(path))
        self.agent, self.cfg, self.lagrange_lambda = build_agent(payload)
        self.env_config: dict[str, Any] = dict(payload.get("env_config") or {})  # what it trained on
        self.last_trace: dict[str, torch.Tensor] = {}  # the planner's trace of the last act()
        seed = int(options.pop("seed", 0)) if options else 0
        if options:
            raise ValueError(f"checkpoint policies take only the option 'seed', got {sorted(options)}")
        self._base_seed = seed
        self._gen = torch.Generator().manual_seed(seed)
        self._state: dict[str, torch.Tensor] = {}
        self._first = True
        self._stats: dict[str, float] = {}
        self._n = 0

    def reset(self, *, seed: int, info: dict[str, Any]) -> None:
        self._gen = torch.Generator().manual_seed(self._base_seed * 1_000_003 + seed)
        self._state = self.agent.initial_state(1)
        self._first = True
        self._stats = {}
        self._n = 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        action, self._state, trace = self.agent.step(
            self._state,
            torch.as_tensor(obs, dtype=torch.float32)[None],
            torch.tensor([self._first]),
            lagrange_lambda=self.lagrange_lambda,
            generator=self._gen,
            mode="plan",
        )
        self._first = False
        self.last_trace = trace
        self._n += 1
        w = trace["router_weights"][0]
        for k, name in enumerate(("rl", "memory", "rule")):
            self._stats[f"w_{name}"] = self._stats.get(f"w_{name}", 0.0) + float(w[k])
        self._stats["uncertainty"] = self._stats.get("uncertainty", 0.0) + float(trace["uncertainty"][0])
        self._stats["feasible_frac"] = self._stats.get("feasible_frac", 0.0) + float(
            trace["feasible_frac"][0]
        )
        return action[0].numpy().astype(np.float64)

    def episode_stats(self) -> dict[str, float]:
        return {k: v / max(self._n, 1) for k, v in self._stats.items()}


def resolve_checkpoint_dir(path: str) -> str:
    """A checkpoint directory, or a run directory whose ``checkpoint/`` is one."""
    if os.path.isfile(os.path.join(path, POLICY_FILE)):
        return path
    inner = os.path.join(path, "checkpoint")
    if os.path.isfile(os.path.join(inner, POLICY_FILE)):
        return inner
    return path


def _is_checkpoint(path: str) -> bool:
    return os.path.isdir(path) and os.path.isfile(os.path.join(resolve_checkpoint_dir(path), POLICY_FILE))


register_checkpoint_loader(_is_checkpoint, CheckpointPolicy)
