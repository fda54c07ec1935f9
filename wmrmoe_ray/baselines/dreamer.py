"""``--algo dreamerv3``: RLlib's DreamerV3 (torch, new API stack), configured, not forked.

What this adds to RLlib's ``DreamerV3``: the env-step and update counts as ``wmrmoe/env_steps``
and ``wmrmoe/learner_updates`` in each result, the episode metrics of the method's runs
(:class:`WMRMoECallbacks`), its replay in the checkpoint (RLlib keeps DreamerV3's buffer out of
it), and ``wmrmoe_policy.pt`` beside each checkpoint: the whole module's tensors (the world model
is the policy's state) with the config as plain data, which ``wmrmoe eval`` loads
(:class:`DreamerBatchPolicy`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from ray.rllib.algorithms.dreamerv3 import DreamerV3, DreamerV3Config

from wmrmoe_ray.baselines.config import DreamerV3BaselineConfig
from wmrmoe_ray.baselines.harness import HarnessAlgorithm
from wmrmoe_ray.rllib.callbacks import WMRMoECallbacks


class BaselineDreamerV3Config(DreamerV3Config):
    def __init__(self, algo_class: type | None = None) -> None:
        super().__init__(algo_class=algo_class or BaselineDreamerV3)
        self.baseline: dict[str, Any] = {}
        self.algo_name = "dreamerv3"
        self.learner_threads: int | None = 1
        self.save_replay = True


def dreamer_rllib_config(cfg: DreamerV3BaselineConfig, config: DreamerV3Config | None = None) -> Any:
    s = cfg.dreamerv3
    config = config if config is not None else BaselineDreamerV3Config()
    config = (
        config.framework("torch")
        .training(
            model_size=s.model_size,
            training_ratio=s.training_ratio,
            batch_size_B=s.batch_size_B,
            batch_length_T=s.batch_length_T,
        )
        .callbacks(WMRMoECallbacks)
        .debugging(seed=cfg.training.seed, log_level="ERROR")
        .reporting(metrics_num_episodes_for_smoothing=100)
    )
    config.baseline = cfg.to_dict()
    return config


def module_spec(cfg: DreamerV3BaselineConfig, obs_dim: int, act_dim: int) -> Any:
    """RLlib's DreamerV3 module spec at ``cfg``'s sizes for the highway CMDP's spaces."""
    import gymnasium as gym

    s = cfg.dreamerv3
    config = (
        DreamerV3Config()
        .framework("torch")
        .environment(
            observation_space=gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32),
            action_space=gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32),
        )
    )
    config.training(model_size=s.model_size, batch_length_T=s.batch_length_T)
    return config.get_rl_module_spec()


class BaselineDreamerV3(HarnessAlgorithm, DreamerV3):
    """RLlib's DreamerV3 plus the counters, its replay in the checkpoint and the policy file (the
    whole module: the world model is the policy's state)."""

    @classmethod
    def get_default_config(cls) -> BaselineDreamerV3Config:
        return BaselineDreamerV3Config()

    def replay(self) -> Any:
        return self.replay_buffer

    def train(self) -> dict[str, Any]:
        result = super().train()
        result["wmrmoe/env_steps"] = self._env_steps
        result["wmrmoe/learner_updates"] = float(result.get("num_grad_updates_lifetime", 0.0))
        return result


class DreamerBatchPolicy:
    """A DreamerV3 checkpoint acting for a group of episodes: RLlib's module's own inference step
    (posterior latent from the observation, the actor's action), its recurrent state carried per
    episode. The module samples its latent; the group's randomness is its own generator, seeded by
    the group's first episode seed, so a record depends only on its episodes."""

    def __init__(self, payload: dict[str, Any]) -> None:
        from wmrmoe_ray.baselines.config import baseline_from_saved

        self.cfg = baseline_from_saved("dreamerv3", payload["method"])
        state = payload["state_dict"]
        obs_dim, act_dim = _space_dims(state)
        self.module = module_spec(self.cfg, obs_dim, act_dim).build()
        self.module.load_state_dict(state, strict=True)
        self.module.eval()
        self._state: dict[str, torch.Tensor] = {}
        self._first = torch.ones(0)
        self._rng = torch.get_rng_state()

    def reset(self, *, seeds: list[int], infos: list[dict[str, Any]]) -> None:
        init = self.module.get_initial_state()
        k = len(seeds)
        self._state = {n: v.unsqueeze(0).repeat(k, *([1] * v.dim())) for n, v in init.items()}
        self._first = torch.ones(k)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(seeds[0]))
            self._rng = torch.get_rng_state()

    def act(self, obs: np.ndarray, live: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(np.asarray(obs), dtype=torch.float32)[:, None]
        with torch.random.fork_rng(devices=[]), torch.no_grad():
            torch.set_rng_state(self._rng)
            out = self.module.forward_inference({"obs": x, "state_in": self._state, "is_first": self._first})
            self._rng = torch.get_rng_state()
        self._state = out["state_out"]
        self._first = torch.zeros_like(self._first)
        return out["actions"][:, 0].numpy().astype(np.float64)

    def episode_stats(self, index: int) -> dict[str, float]:
        return {}


def _space_dims(state: dict[str, Any]) -> tuple[int, int]:
    """Observation and action widths from the encoder's first and the actor's std head's last layer
    (``wmrmoe_policy.pt`` holds tensors, not spaces)."""
    enc = [v for k, v in state.items() if k.startswith("encoder.") and k.endswith("weight") and v.dim() == 2]
    std = [
        v
        for k, v in state.items()
        if k.startswith("actor.std_mlp.") and k.endswith("weight") and v.dim() == 2
    ]
    if not enc or not std:
        raise ValueError("wmrmoe_policy.pt: not a DreamerV3 module's tensors (no encoder or actor found)")
    return int(enc[0].shape[1]), int(std[-1].shape[0])
