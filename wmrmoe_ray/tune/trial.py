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

from wmrmoe_ray.baselines.config import PLANNER_ALGOS
from wmrmoe_ray.core.strict_config import from_mapping
from wmrmoe_ray.tune.spec import cell_algo, cell_configs

TRIAL_RESULT_KEYS = ("env_steps", "SR", "AER", "AEC", "lambda", "w_rl", "w_memory", "w_rule")

# Fault injection for the tests (tests/test_tune_faults.py), read in the trial's process:
#   WMRMOE_FAULT_TRIAL_RAISE_ONCE=DIR  the first trial to pass a checkpoint raises once after it
#                                      (DIR/raised marks that it did), so Tune retries it from there
#   WMRMOE_FAULT_TRIAL_FAIL_SEED=S     the trial of training seed S raises on every try
RAISE_ONCE_ENV = "WMRMOE_FAULT_TRIAL_RAISE_ONCE"
FAIL_SEED_ENV = "WMRMOE_FAULT_TRIAL_FAIL_SEED"


class InjectedTrialFault(RuntimeError):
    """Raised by the fault-injection hooks above, never otherwise."""


def _inject_faults(seed: int, checkpointed: bool) -> None:
    fail = os.environ.get(FAIL_SEED_ENV)
    if fail not in (None, "") and int(fail) == seed:
        raise InjectedTrialFault(f"{FAIL_SEED_ENV}={fail}: this trial fails on every try")
    marker_dir = os.environ.get(RAISE_ONCE_ENV)
    if marker_dir and checkpointed:
        marker = os.path.join(marker_dir, "raised")
        try:
            fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)  # once per sweep, race-free
        except FileExistsError:
            return
        os.write(fd, f"seed {seed}\n".encode())
        os.close(fd)
        raise InjectedTrialFault(f"{RAISE_ONCE_ENV}: raised once after a checkpoint (seed {seed})")


def build_algo_config(method: Any, env_cfg: Any, runners: Any, algo: str = "wmrmoe") -> Any:
    from wmrmoe_ray.envs import ENV_ID

    custom = {runners.rollout_resource: 1} if runners.rollout_resource else {}
    if algo not in PLANNER_ALGOS:
        from wmrmoe_ray.baselines.build import baseline_algo_config

        return baseline_algo_config(
            algo,
            method,
            env_cfg.to_dict(),
            num_env_runners=runners.num_env_runners,
            num_envs_per_runner=runners.num_envs_per_runner,
            rollout_fragment_length=runners.rollout_fragment_length,
            custom_resources=custom,
        )
    from wmrmoe_ray.rllib.algorithm import WMRMoEConfig

    config = (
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
    config.algo_name = algo
    return config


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
    algo_name = cell_algo(cell)
    algo_cfg = build_algo_config(method, env_cfg, spec.runners, algo_name)
    algo = algo_cfg.build_algo()
    try:
        ckpt = tune.get_checkpoint()
        if ckpt is not None:  # a resumed sweep, or Tune's retry of a trial that raised
            with ckpt.as_directory() as path:
                verify_manifest(path)  # before its pickled state runs (rllib/manifest.py)
                algo.restore_from_path(path)
        restored_env_steps = int(algo._env_steps)
        seed = int(method.training.seed)
        checkpointed = False
        runner_nodes = sorted(
            {r["node_id"] for r in runner_locations(algo)} or {ray.get_runtime_context().get_node_id()}
        )
        trial_node = ray.get_runtime_context().get_node_id()  # where this trial's learner runs
        t0 = last_save = time.perf_counter()
        stop = spec.budget.stop_env_steps
        while algo._env_steps < stop:
            _inject_faults(seed, checkpointed)
            result = algo.train()
            row = result_row(result, time.perf_counter() - t0, algo_name)
            row["runner_nodes"] = ",".join(runner_nodes)
            row["trial_node"] = trial_node
            row["restored_env_steps"] = restored_env_steps  # 0 unless it continued a checkpoint
            done = algo._env_steps >= stop
            if done or spec.budget.checkpoint_due(algo.iteration, time.perf_counter() - last_save):
                with tempfile.TemporaryDirectory() as tmp:
                    path = os.path.join(tmp, "checkpoint")
                    algo.save_to_path(path)
                    write_manifest(path)
                    tune.report(row, checkpoint=tune.Checkpoint.from_directory(path))
                checkpointed = True
                last_save = time.perf_counter()
            else:
                tune.report(row)
    finally:
        algo.stop()
