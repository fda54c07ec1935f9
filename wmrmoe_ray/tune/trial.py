"""One Tune trial: train WM-RMoE for one cell, reporting every iteration, checkpointing as it goes.

A function trainable (not ``tune.Tuner(WMRMoE)`` directly) so that a cell's overrides go through
the same strict config path as ``wmrmoe train``, and so that the trial resumes from its last
checkpoint (``tune.get_checkpoint()``) when a sweep is restarted with ``--resume``.
"""

from __future__ import annotations

import os
import tempfile
import time
from typing import Any

from ray import tune

from wmrmoe_ray.core.strict_config import from_mapping
from wmrmoe_ray.tune.spec import cell_configs

TRIAL_RESULT_KEYS = ("env_steps", "SR", "AER", "AEC", "lambda", "w_rl", "w_memory", "w_rule")


def build_algo_config(method: Any, env_cfg: Any, runners: Any) -> Any:
    from wmrmoe_ray.envs import ENV_ID
    from wmrmoe_ray.rllib.algorithm import WMRMoEConfig

    custom = {runners.rollout_resource: 1} if runners.rollout_resource else {}
    return (
        WMRMoEConfig()
        .environment(ENV_ID, env_config=env_cfg.to_dict())
        .env_runners(
            num_env_runners=runners.num_env_runners,
            num_envs_per_env_runner=runners.num_envs_per_runner,
            rollout_fragment_length=runners.rollout_fragment_length,
            custom_resources_per_env_runner=custom,
        )
        .training(method=method.to_dict())
        .learners(num_learners=0)
        .debugging(seed=method.training.seed, log_level="ERROR")
        .reporting(metrics_num_episodes_for_smoothing=100)
    )


def train_trial(config: dict[str, Any]) -> None:
    """Tune entry point; ``config = {"spec": SweepSpec as dict, "cell": {...}}``."""
    import ray
    import torch

    from wmrmoe_ray.rllib.manifest import verify_manifest, write_manifest
    from wmrmoe_ray.training import result_row, runner_locations
    from wmrmoe_ray.tune.spec import SweepSpec

    torch.set_num_threads(1)
    spec = from_mapping(SweepSpec, config["spec"])
    cell = dict(config["cell"])
    method, env_cfg = cell_configs(spec, cell)
    algo_cfg = build_algo_config(method, env_cfg, spec.runners)
    algo = algo_cfg.build_algo()
    try:
        ckpt = tune.get_checkpoint()
        if ckpt is not None:
            with ckpt.as_directory() as path:
                verify_manifest(path)  # before its pickled state runs (rllib/manifest.py)
                algo.restore_from_path(path)
        runner_nodes = sorted(
            {r["node_id"] for r in runner_locations(algo)} or {ray.get_runtime_context().get_node_id()}
        )
        t0 = time.perf_counter()
        stop = spec.budget.stop_env_steps
        while algo._env_steps < stop:
            result = algo.train()
            row = result_row(result, time.perf_counter() - t0)
            row["runner_nodes"] = ",".join(runner_nodes)
            done = algo._env_steps >= stop
            if done or algo.iteration % spec.budget.checkpoint_every == 0:
                with tempfile.TemporaryDirectory() as tmp:
                    path = os.path.join(tmp, "checkpoint")
                    algo.save_to_path(path)
                    write_manifest(path)
                    tune.report(row, checkpoint=tune.Checkpoint.from_directory(path))
            else:
                tune.report(row)
    finally:
        algo.stop()
