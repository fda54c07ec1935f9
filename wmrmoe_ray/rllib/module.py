"""The RLModule: a thin, stateful wrapper around :class:`wmrmoe_ray.core.agent.Agent`.

It owns the trainable parts (world model, long-term expert, router) so that RLlib syncs and
checkpoints them, and the Lagrange multiplier as buffers (``lagrange_lambda``, ``lagrange_updates``)
so that lambda travels to the env runners with the weights. ``_forward_exploration`` /
``_forward_inference`` call one :meth:`Agent.step`; the per-env agent state (RSSM state, previous
action, planner memory) is RLlib's ``STATE_IN`` / ``STATE_OUT``; the plan trace columns come out as
extra model outputs and are stored with the episodes.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch
from ray.rllib.core.columns import Columns
from ray.rllib.core.rl_module.torch.torch_rl_module import TorchRLModule

from wmrmoe_ray.core.agent import TRACE_COLUMNS, Agent
from wmrmoe_ray.core.config import MethodConfig, build_parts

IS_FIRST = "is_first"


class WMRMoERLModule(TorchRLModule):
    """``model_config = {"method": MethodConfig.to_dict()}``."""

    def setup(self) -> None:
        self.method_cfg = MethodConfig.from_dict(self.model_config["method"])
        parts = build_parts(self.method_cfg, device="cpu")
        self.world_model = parts.world_model
        self.expert = parts.expert
        self.router = parts.router
        self.register_buffer("lagrange_lambda", torch.tensor(float(parts.lagrange.value)))
        self.register_buffer("lagrange_updates", torch.tensor(0, dtype=torch.long))
        self.agent = Agent(parts, self.method_cfg)
        self._generator = torch.Generator().manual_seed(self.method_cfg.training.seed)
        self._initial_state_np: dict[str, np.ndarray] | None = None
        self.act_seconds = 0.0  # time spent in Agent.step (the planner's share of sampling)
        self.act_calls = 0
        self.force_mode: str | None = None  # benchmarks: act in this mode whatever the step count
        self.warm_seconds = 0.0  # time of warm_planner (the env runner calls it when its env exists)

    # -- RLlib API -----------------------------------------------------------------------
    def get_initial_state(self) -> dict[str, np.ndarray]:
        if self._initial_state_np is None:
            with torch.no_grad():
                state = self.agent.initial_state(1)
            self._initial_state_np = {k: v[0].cpu().numpy().astype(np.float32) for k, v in state.items()}
        return {k: v.copy() for k, v in self._initial_state_np.items()}

    def set_seed(self, seed: int) -> None:
        """Seed the planner's generator (the env runner calls this with its worker index)."""
        self._generator = torch.Generator().manual_seed(int(seed))

    def generator_state(self) -> torch.Tensor:
        return self._generator.get_state()

    def warm_planner(self, obs: torch.Tensor, steps: int = 2) -> float:
        """Plan ``steps`` times from a reset on ``obs (B, D)`` (one env's first observation
        repeated for the runner's B envs) and discard the results: the planner's buffers and the
        allocator's arenas then exist before the first real decision (no latency spike at the
        planner's start, no memory step late in a run). The second step carries the first's state,
        so that the memory expert's path is warmed too. Uses its own generator, so the planner's
        random stream, the agent state and the counters are untouched. Returns seconds."""
        t0 = time.perf_counter()
        obs = torch.as_tensor(obs, dtype=torch.float32)
        B = obs.shape[0]
        generator = torch.Generator().manual_seed(0)
        with torch.no_grad():
            state = self.agent.initial_state(B)
            for k in range(steps):
                _, state, _ = self.agent.step(
                    state,
                    obs,
                    torch.full((B,), 1.0 if k == 0 else 0.0),
                    lagrange_lambda=float(self.lagrange_lambda),
                    generator=generator,
                    mode="plan",
                )
        self.warm_seconds = time.perf_counter() - t0
        return self.warm_seconds

    def _forward_inference(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
        return self._act(batch, mode="plan", noise=0.0)

    def _forward_exploration(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
        training = self.method_cfg.training
        if self.force_mode is not None:
            return self._act(batch, mode=self.force_mode, noise=0.0)
        t = int(kwargs.get("t", 0) or 0)
        if t < training.planner_start_steps:
            return self._act(batch, mode=training.prefill_policy, noise=training.prefill_noise)
        return self._act(batch, mode="plan", noise=training.explore_noise)

    def _forward_train(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
        # The learner computes every loss from the replayed batch itself (core losses).
        return {}

    # -- acting --------------------------------------------------------------------------
    def _act(self, batch: dict[str, Any], *, mode: str, noise: float) -> dict[str, Any]:
        obs = batch[Columns.OBS]
        if obs.dim() == 3:  # (B, T=1, D): RLlib adds a time rank for stateful modules
            obs = obs[:, 0]
        B = obs.shape[0]
        is_first = batch.get(IS_FIRST)
        if is_first is None:
            is_first = torch.zeros(B)
        is_first = torch.as_tensor(is_first).reshape(B)
        state = {k: torch.as_tensor(v) for k, v in batch[Columns.STATE_IN].items()}
        t0 = time.perf_counter()
        action, next_state, trace = self.agent.step(
            state,
            obs,
            is_first,
            lagrange_lambda=float(self.lagrange_lambda),
            generator=self._generator,
            mode=mode,  # type: ignore[arg-type]
            noise=noise,
        )
        self.act_seconds += time.perf_counter() - t0
        self.act_calls += 1
        out: dict[str, Any] = {Columns.ACTIONS: action[:, None], Columns.STATE_OUT: next_state}
        for key in TRACE_COLUMNS:
            out[f"trace_{key}"] = trace[key][:, None]
        return out
