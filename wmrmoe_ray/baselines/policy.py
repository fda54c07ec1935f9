"""Evaluate a baseline's checkpoint (``wmrmoe train --algo sac``) with ``wmrmoe eval --policy DIR``.

The checkpoint's ``wmrmoe_policy.pt`` holds the policy network's tensors and the baseline's config
as plain data (``torch.load(weights_only=True)``; nothing is unpickled). The network is rebuilt as
RLlib's own inference-only module and acts deterministically: the squashed Gaussian's mode
``tanh(mean)``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from wmrmoe_ray.baselines.config import RLLIB_BASELINES, baseline_from_saved
from wmrmoe_ray.envs.config import CMDPConfig
from wmrmoe_ray.eval.policies import register_checkpoint_loader
from wmrmoe_ray.rllib.policy_file import (
    checkpoint_payload,
    load_policy_payload,
    payload_algo,
    resolve_checkpoint_dir,
)


def build_sac_module(cfg: Any, obs_dim: int, act_dim: int) -> Any:
    """RLlib's SAC module, inference part only, at ``cfg``'s sizes (random weights)."""
    import gymnasium as gym
    from ray.rllib.algorithms.sac.torch.default_sac_torch_rl_module import DefaultSACTorchRLModule
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    spec = RLModuleSpec(
        module_class=DefaultSACTorchRLModule,
        observation_space=gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32),
        action_space=gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32),
        inference_only=True,
        model_config={"fcnet_hiddens": list(cfg.sac.hidden), "twin_q": True},
    )
    return spec.build()


class SACBatchPolicy:
    """A SAC-family checkpoint's policy network (``sac``, ``sac-lag``, ``cvpo``): one forward per
    step for the group, acting with the squashed Gaussian's mode."""

    def __init__(self, payload: dict[str, Any]) -> None:
        self.cfg = baseline_from_saved(payload_algo(payload), payload["method"])
        state = payload["state_dict"]
        obs_dim = int(state["pi_encoder.net.mlp.0.weight"].shape[1])
        act_dim = (
            int(next(v for k, v in state.items() if k.endswith(".weight") and k.startswith("pi.")).shape[0])
            // 2
        )
        self.module = build_sac_module(self.cfg, obs_dim, act_dim)
        self.module.load_state_dict(state, strict=True)
        self.module.eval()
        self._dist = self.module.get_inference_action_dist_cls()

    def reset(self, *, seeds: list[int], infos: list[dict[str, Any]]) -> None:
        pass

    def act(self, obs: np.ndarray, live: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            out = self.module.forward_inference(
                {"obs": torch.as_tensor(np.asarray(obs), dtype=torch.float32)}
            )
            mean = self._dist.from_logits(out["action_dist_inputs"]).loc
            # the squashed Gaussian's mode on the action box [-1, 1]^2; RLlib's to_deterministic()
            # would return the unsquashed mean, which the env runner then clips
            action = torch.tanh(mean)
        return action.numpy().astype(np.float64)


class BaselineBatchPolicy:
    """A baseline's checkpoint acting for a group of episodes: the options checked, the policy
    file read, and the algo's own policy (:class:`SACBatchPolicy`, or DreamerV3's recurrent
    :class:`~wmrmoe_ray.baselines.dreamer.DreamerBatchPolicy`) doing the acting."""

    def __init__(self, path: str, env_cfg: CMDPConfig, options: dict[str, Any]) -> None:
        if options:
            raise ValueError(
                f"baseline checkpoints (sac, sac-lag, cvpo, dreamerv3) take no --policy-option and no "
                f"--safety-layer (they have no planner), got {sorted(options)}; drop them"
            )
        payload = load_policy_payload(resolve_checkpoint_dir(path))
        self.algo = payload_algo(payload)
        self.env_config: dict[str, Any] = dict(payload.get("env_config") or {})
        if self.algo == "dreamerv3":
            from wmrmoe_ray.baselines.dreamer import DreamerBatchPolicy

            self._impl: Any = DreamerBatchPolicy(payload)
        else:
            self._impl = SACBatchPolicy(payload)

    def reset(self, *, seeds: list[int], infos: list[dict[str, Any]]) -> None:
        self._impl.reset(seeds=seeds, infos=infos)

    def act(self, obs: np.ndarray, live: np.ndarray) -> np.ndarray:
        return self._impl.act(obs, live)

    def episode_stats(self, index: int) -> dict[str, float]:
        return {}


class BaselinePolicy:
    """The same, one episode at a time."""

    def __init__(self, path: str, env_cfg: CMDPConfig, options: dict[str, Any]) -> None:
        self._batch = BaselineBatchPolicy(path, env_cfg, options)

    def reset(self, *, seed: int, info: dict[str, Any]) -> None:
        self._batch.reset(seeds=[seed], infos=[info])

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self._batch.act(np.asarray(obs)[None], np.ones(1, dtype=bool))[0]

    def episode_stats(self) -> dict[str, float]:
        return {}


def _is_baseline_checkpoint(path: str) -> bool:
    payload = checkpoint_payload(path)
    return payload is not None and payload_algo(payload) in RLLIB_BASELINES


register_checkpoint_loader(_is_baseline_checkpoint, BaselinePolicy, BaselineBatchPolicy)
