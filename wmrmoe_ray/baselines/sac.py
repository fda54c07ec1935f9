"""``--algo sac``: RLlib's SAC on the new API stack, configured for the highway CMDP, not forked.

What this adds to RLlib's ``SAC``: the env-step count and learner-update count as
``wmrmoe/env_steps`` and ``wmrmoe/learner_updates`` in each result (what ``wmrmoe train`` writes
to ``results.parquet``), the episode metrics of the method's runs (``env/success``,
``env/cost``, ... from :class:`WMRMoECallbacks`), the replay in
the checkpoint and ``wmrmoe_policy.pt`` (both :class:`HarnessAlgorithm`) beside each checkpoint:
the policy network's tensors with the config as plain data, which ``wmrmoe eval --policy`` loads
without unpickling anything (:mod:`wmrmoe_ray.baselines.policy`).
"""

from __future__ import annotations

from typing import Any

from ray.rllib.algorithms.sac import SAC, SACConfig
from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig

from wmrmoe_ray.baselines.config import SACBaselineConfig
from wmrmoe_ray.baselines.harness import HarnessAlgorithm
from wmrmoe_ray.rllib.callbacks import WMRMoECallbacks

POLICY_PREFIXES = ("pi_encoder.", "pi.")  # the inference-only module's tensors (policy network)


class BaselineSACConfig(SACConfig):
    def __init__(self, algo_class: type | None = None) -> None:
        super().__init__(algo_class=algo_class or BaselineSAC)
        self.baseline: dict[str, Any] = {}  # SACBaselineConfig.to_dict(), saved in the policy file
        self.algo_name = "sac"
        self.learner_threads: int | None = 1  # the local learner's torch threads (None: torch's default)
        self.save_replay = True  # the replay goes into the checkpoint (HarnessAlgorithm)
        self.replay_type = "PrioritizedEpisodeReplayBuffer"  # RLlib's, by the name it accepts


def sac_config(cfg: SACBaselineConfig, config: BaselineSACConfig | None = None) -> SACConfig:
    """``config`` (a :class:`BaselineSACConfig` by default) with ``cfg``'s settings applied."""
    s = cfg.sac
    config = config if config is not None else BaselineSACConfig()
    # RLlib sets its sample/update round robin from training_intensity against a "native ratio"
    # that counts num_env_runners + 1 samplers (dqn.calculate_rr_weights); only the remote runners
    # sample where there are any, so scale the intensity to give updates_per_step as asked
    runners = int(config.num_env_runners or 0)
    intensity = s.training_intensity * max(runners, 1) / (runners + 1)
    config = (
        config.training(
            actor_lr=s.actor_lr,
            critic_lr=s.critic_lr,
            alpha_lr=s.alpha_lr,
            initial_alpha=s.initial_alpha,
            gamma=s.gamma,
            tau=s.tau,
            n_step=s.n_step,
            train_batch_size_per_learner=s.batch_size,
            training_intensity=intensity,
            num_steps_sampled_before_learning_starts=s.learning_starts,
            replay_buffer_config={
                "type": config.replay_type,
                "capacity": s.replay_capacity,
                "alpha": 0.6,
                "beta": 0.4,
            },
        )
        .rl_module(model_config=DefaultModelConfig(fcnet_hiddens=list(s.hidden)))
        .callbacks(WMRMoECallbacks)
        .debugging(seed=cfg.training.seed, log_level="ERROR")
        .reporting(metrics_num_episodes_for_smoothing=100)
    )
    config.baseline = cfg.to_dict()
    return config


class BaselineSAC(HarnessAlgorithm, SAC):
    """RLlib's SAC plus the counters and the policy file that ``wmrmoe train``/``eval`` use."""

    @classmethod
    def get_default_config(cls) -> BaselineSACConfig:
        return BaselineSACConfig()

    def train(self) -> dict[str, Any]:
        result = super().train()
        learner = (result.get("learners") or {}).get("default_policy") or {}
        result["wmrmoe/env_steps"] = self._env_steps
        result["wmrmoe/learner_updates"] = (
            learner.get("num_module_steps_trained_lifetime", 0.0) / self.config.train_batch_size_per_learner
        )
        return result

    def policy_state(self) -> dict[str, Any]:
        """The policy network's tensors (the learner's module, inference part only)."""
        return {k: v for k, v in super().policy_state().items() if k.startswith(POLICY_PREFIXES)}
