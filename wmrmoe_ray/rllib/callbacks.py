"""Episode metrics on the env runners (``env/...`` and ``planner/...``).

Per-step sums live in ``episode.custom_data``, which RLlib carries across episode chunks, so the
figures cover whole episodes even when an episode spans several ``sample()`` calls.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from ray.rllib.callbacks.callbacks import RLlibCallback

from wmrmoe_ray.core.router import EXPERT_NAMES
from wmrmoe_ray.rllib.memory import keep_freed_memory

# episodes in the runner's running means; the driver merges each iteration's reduced runner metrics,
# so a result (and results.parquet) holds the episodes finished in that iteration only
WINDOW = 100


class WMRMoECallbacks(RLlibCallback):
    def on_episode_start(self, *, episode: Any, env_runner: Any = None, **kwargs: Any) -> None:
        """Once per env runner module, before its first action: seed the planner's generator with
        the runner's index and warm the planner for the runner's envs. (RLlib creates the env
        before the module, so ``on_environment_created`` would find no module.)"""
        module = getattr(env_runner, "module", None)
        if module is None or not hasattr(module, "set_seed") or getattr(module, "runner_ready", False):
            return
        module.runner_ready = True
        seed = int(module.method_cfg.training.seed) * 1000 + int(getattr(env_runner, "worker_index", 0) or 0)
        module.set_seed(seed)
        keep_freed_memory()  # the warm-up's working memory stays for the plans (rllib/memory.py)
        obs = np.asarray(episode.get_observations(-1), dtype=np.float32).reshape(1, -1)
        batch = int(getattr(env_runner, "num_envs", 1) or 1)
        module.warm_planner(torch.as_tensor(np.repeat(obs, batch, axis=0)))

    def on_episode_step(self, *, episode: Any, **kwargs: Any) -> None:
        data = episode.custom_data
        info = episode.get_infos(-1)
        data["cost"] = data.get("cost", 0.0) + float(info.get("cost", 0.0))
        data["speed"] = data.get("speed", 0.0) + float(info.get("speed", 0.0))
        data["steps"] = data.get("steps", 0) + 1
        data["crashed"] = bool(info.get("crashed", False)) or data.get("crashed", False)
        data["offroad"] = bool(info.get("offroad", False)) or data.get("offroad", False)
        data["distance"] = float(info.get("distance", 0.0))
        try:
            planned = float(episode.get_extra_model_outputs("trace_planned", -1))
        except (KeyError, IndexError):
            return
        if planned > 0.5:
            w = np.asarray(episode.get_extra_model_outputs("trace_router_weights", -1), dtype=float)
            data["planned"] = data.get("planned", 0) + 1
            data["w"] = (np.asarray(data.get("w", np.zeros(len(w)))) + w).tolist()
            share = np.asarray(episode.get_extra_model_outputs("trace_elite_share", -1), dtype=float)
            data["elite"] = (np.asarray(data.get("elite", np.zeros(len(share)))) + share).tolist()
            for key in ("uncertainty", "feasible_frac", "fallback", "shielded"):
                data[key] = data.get(key, 0.0) + float(episode.get_extra_model_outputs(f"trace_{key}", -1))

    def on_episode_end(self, *, episode: Any, metrics_logger: Any = None, **kwargs: Any) -> None:
        if metrics_logger is None:
            return
        data = episode.custom_data
        steps = max(int(data.get("steps", 0)), 1)
        success = not (data.get("crashed", False) or data.get("offroad", False))
        values = {
            "env/cost": data.get("cost", 0.0),
            "env/success": float(success),
            "env/crash": float(data.get("crashed", False)),
            "env/departure": float(data.get("offroad", False)),
            "env/speed": data.get("speed", 0.0) / steps,
            "env/distance": data.get("distance", 0.0),
        }
        planned = int(data.get("planned", 0))
        if planned:
            w = np.asarray(data["w"]) / planned
            for k, name in enumerate(EXPERT_NAMES):
                values[f"planner/w_{name}"] = float(w[k])
            if "elite" in data:
                share = np.asarray(data["elite"]) / planned
                for k, name in enumerate(EXPERT_NAMES):
                    values[f"planner/elite_{name}"] = float(share[k])
            values["planner/uncertainty"] = data["uncertainty"] / planned
            values["planner/feasible_frac"] = data["feasible_frac"] / planned
            values["planner/fallback"] = data["fallback"] / planned
            values["planner/shielded"] = data["shielded"] / planned
        values["planner/planned_frac"] = planned / steps
        for key, value in values.items():
            metrics_logger.log_value(key, float(value), reduce="mean", window=WINDOW)
