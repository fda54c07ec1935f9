"""Run one evaluation episode and return a plain record (no Ray here)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from wmrmoe_ray.eval.policies import Policy


def run_episode(env: Any, policy: Policy, seed: int) -> dict[str, Any]:
    """One episode of ``policy`` on ``env`` from ``reset(seed=seed)``; the per-episode record.

    Metrics (README "Metrics"): return = sum of rewards, cost = sum of costs, success = no
    collision and no road departure, mean_speed = mean forward speed over steps [m/s],
    distance = longitudinal distance travelled [m].
    """
    t0 = time.perf_counter()
    obs, info = env.reset(seed=seed)
    policy.reset(seed=seed, info=info)
    ret = cost = cost_drf = cost_out = cost_col = 0.0
    speeds: list[float] = []
    crashed = offroad = False
    distance = 0.0
    steps = 0
    done = False
    while not done:
        action = policy.act(obs)
        obs, reward, terminated, truncated, step_info = env.step(action)
        ret += reward
        cost += step_info["cost"]
        cost_drf += step_info["cost_drf"]
        cost_out += step_info["cost_out"]
        cost_col += step_info["cost_col"]
        speeds.append(step_info["speed"])
        crashed |= step_info["crashed"]
        offroad |= step_info["offroad"]
        distance = step_info["distance"]
        steps += 1
        done = terminated or truncated
    record: dict[str, Any] = {
        "seed": seed,
        "return": ret,
        "cost": cost,
        "cost_drf": cost_drf,
        "cost_out": cost_out,
        "cost_col": cost_col,
        "success": not (crashed or offroad),
        "crashed": crashed,
        "offroad": offroad,
        "steps": steps,
        "mean_speed": float(np.mean(speeds)) if speeds else 0.0,
        "distance": distance,
        "density_level": info["density_level"],
        "density_factor": info["density_factor"],
        "density_measured": info["density_measured"],
        "density_rho0": float(info["density_rho0"]),
        "simulator": info["simulator"],
        "wall_s": time.perf_counter() - t0,
    }
    for name, values in info["traffic"].items():
        record[f"traffic_{name}"] = [float(v) for v in values]
    for key, value in policy.episode_stats().items():
        record[f"policy_{key}"] = value
    return record
