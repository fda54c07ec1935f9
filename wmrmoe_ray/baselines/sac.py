"""``--algo sac``: RLlib's SAC on the new API stack, configured for the highway CMDP, not forked.

What this adds to RLlib's ``SAC``: the env-step count and learner-update count as
``wmrmoe/env_steps`` and ``wmrmoe/learner_updates`` in each result (what ``wmrmoe train`` writes
to ``results.parquet``), the episode metrics of the method's runs (``env/success``,
``env/cost``, ... from :class:`WMRMoECallbacks`), the replay in
the checkpoint (RLlib's new-stack checkpoints hold none), and ``wmrmoe_policy.pt`` beside each checkpoint:
the policy network's tensors with the config as plain data, which ``wmrmoe eval --policy`` loads
without unpickling anything (:mod:`wmrmoe_ray.baselines.policy`).
"""

from __future__ import annotations

from typing import Any

from ray.rllib.algorithms.sac import SAC, SACConfig
from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
from ray.rllib.utils.metrics import ENV_RUNNER_RESULTS, NUM_ENV_STEPS_SAMPLED_LIFETIME

from wmrmoe_ray.baselines.config import SACBaselineConfig
from wmrmoe_ray.rllib.callbacks import WMRMoECallbacks
from wmrmoe_ray.rllib.policy_file import save_policy

POLICY_PREFIXES = ("pi_encoder.", "pi.")  # the inference-only module's tensors (policy network)


class BaselineSACConfig(SACConfig):
    def __init__(self, algo_class: type | None = None) -> None:
        super().__init__(algo_class=algo_class or BaselineSAC)
        self.baseline: dict[str, Any] = {}  # SACBaselineConfig.to_dict(), saved in the policy file
        self.algo_name = "sac"
        self.learner_threads: int | None = 1  # the local learner's torch threads (None: torch's default)


def sac_config(cfg: SACBaselineConfig, config: SACConfig | None = None) -> SACConfig:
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
                "type": "PrioritizedEpisodeReplayBuffer",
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
    config.store_buffer_in_checkpoints = True
    return config


class BaselineSAC(SAC):
    """RLlib's SAC plus the counters and the policy file that ``wmrmoe train``/``eval`` use."""

    @classmethod
    def get_default_config(cls) -> BaselineSACConfig:
        return BaselineSACConfig()

    def setup(self, config: Any) -> None:
        threads = getattr(config, "learner_threads", None)
        if threads and config.num_learners == 0:  # the learner runs in this process
            import torch

            torch.set_num_threads(int(threads))
        super().setup(config)
        self.progress = None  # wmrmoe train sets a printer; SAC has no long phase to report
        self.replay_restored = False  # set_state: the checkpoint held the replay

    @property
    def _env_steps(self) -> int:
        return int(self.metrics.peek((ENV_RUNNER_RESULTS, NUM_ENV_STEPS_SAMPLED_LIFETIME), default=0))

    def train(self) -> dict[str, Any]:
        result = super().train()
        learner = (result.get("learners") or {}).get("default_policy") or {}
        result["wmrmoe/env_steps"] = self._env_steps
        result["wmrmoe/learner_updates"] = (
            learner.get("num_module_steps_trained_lifetime", 0.0) / self.config.train_batch_size_per_learner
        )
        return result

    # RLlib's new-stack checkpoints hold no replay (its store_buffer_in_checkpoints is the old
    # stack's): the replay goes into our part of the state unless --no-save-replay
    def get_state(self, *args: Any, **kwargs: Any) -> dict[str, Any]:
        state = super().get_state(*args, **kwargs)
        if getattr(self.config, "store_buffer_in_checkpoints", True) and self.local_replay_buffer is not None:
            state["wmrmoe_replay"] = self.local_replay_buffer.get_state()
        return state

    def set_state(self, state: dict[str, Any]) -> None:
        super().set_state(state)
        self.replay_restored = "wmrmoe_replay" in state
        if self.replay_restored:
            self.local_replay_buffer.set_state(state["wmrmoe_replay"])

    def policy_state(self) -> dict[str, Any]:
        """The policy network's tensors (the learner's module, inference part only)."""
        state = self.learner_group.get_state(components="learner/rl_module/default_policy")
        module = state["learner"]["rl_module"]["default_policy"]
        return {k: v for k, v in module.items() if k.startswith(POLICY_PREFIXES)}

    def save_to_path(self, path: Any = None, *args: Any, **kwargs: Any) -> str:
        """RLlib's checkpoint plus ``wmrmoe_policy.pt`` (tensors and plain data only)."""
        path = super().save_to_path(path, *args, **kwargs)
        save_policy(
            str(path),
            self.policy_state(),
            dict(self.config.baseline),
            dict(self.config.env_config),
            algo=self.config.algo_name,
        )
        return str(path)
