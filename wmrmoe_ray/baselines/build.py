"""A baseline's RLlib config, for ``wmrmoe train --algo`` and for sweep trials alike."""

from __future__ import annotations

from typing import Any


def baseline_algo_config(
    algo: str,
    cfg: Any,
    env_config: dict[str, Any],
    *,
    num_env_runners: int,
    num_envs_per_runner: int,
    rollout_fragment_length: int,
    custom_resources: dict[str, float] | None = None,
    gpus_per_env_runner: float = 0.0,
    learner_gpus: int = 0,
    save_replay: bool = True,
    learner_threads: int | None = 1,
) -> Any:
    """The RLlib config of baseline ``algo`` (``sac``, ``sac-lag``) with its settings ``cfg``, on
    the highway CMDP with ``env_config`` and the method's env-runner and learner placement."""
    from wmrmoe_ray.baselines.dreamer import BaselineDreamerV3Config, dreamer_rllib_config
    from wmrmoe_ray.baselines.sac import BaselineSACConfig, sac_config
    from wmrmoe_ray.baselines.sac_lag import (
        BaselineCVPOConfig,
        BaselineSACLagConfig,
        cvpo_config,
        sac_lag_config,
    )
    from wmrmoe_ray.envs import ENV_ID

    builders = {
        "dreamerv3": (BaselineDreamerV3Config, dreamer_rllib_config),
        "sac": (BaselineSACConfig, sac_config),
        "sac-lag": (BaselineSACLagConfig, sac_lag_config),
        "cvpo": (BaselineCVPOConfig, cvpo_config),
    }
    if algo not in builders:
        raise ValueError(f"--algo {algo}: no RLlib config for it; choose one of {', '.join(builders)}.")
    config_class, apply = builders[algo]
    config = (
        config_class()
        .environment(ENV_ID, env_config=dict(env_config))
        .env_runners(
            num_env_runners=num_env_runners,
            num_envs_per_env_runner=num_envs_per_runner,
            rollout_fragment_length=rollout_fragment_length,
            num_gpus_per_env_runner=gpus_per_env_runner,
            custom_resources_per_env_runner=dict(custom_resources or {}),
        )
        .learners(num_learners=0, num_gpus_per_learner=learner_gpus)
    )
    config = apply(cfg, config)
    config.save_replay = bool(save_replay)  # the replay in the checkpoint (HarnessAlgorithm)
    config.learner_threads = learner_threads
    return config
