"""Run evaluation episodes and return plain records (no Ray here).

:func:`run_episode` runs one episode of a single-env policy; :func:`run_episode_group` runs a
group of episodes in lockstep through a :class:`BatchPolicy` (one batched planning call per step
for all of the group's live episodes). Both build the same per-episode record.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from wmrmoe_ray.eval.policies import BatchPolicy, Policy


class EpisodeRecorder:
    """Accumulates one episode's figures, step by step, into its record.

    Metrics (README "Metrics"): return = sum of rewards, cost = sum of costs, success = no
    collision and no road departure, mean_speed = mean forward speed over steps [m/s],
    distance = longitudinal distance travelled [m]; return_effi and return_comf = the sums of the
    reward's two terms r_effi and r_comf before their weights w_e, w_c (comfort <= 0).
    """

    def __init__(self, seed: int, info: dict[str, Any]) -> None:
        self.seed, self.info = seed, info
        self.t0 = time.perf_counter()
        self.ret = self.cost = self.cost_drf = self.cost_out = self.cost_col = 0.0
        self.ret_effi = self.ret_comf = 0.0
        self.speeds: list[float] = []
        self.crashed = self.offroad = False
        self.distance = 0.0
        self.steps = 0
        self.wall_s = 0.0
        self.trajectory: dict[str, list[Any]] | None = None  # poses per step, when recorded

    def pose(self, env: Any, shielded: bool = False) -> None:
        """Record every vehicle's pose now (``env.scene()``: x, y [m], heading [rad]) and whether a
        safety layer's shield chose the action that led here."""
        if self.trajectory is None:
            self.trajectory = {"ego": [], "others": [], "shielded": []}
        sc = env.scene()
        self.trajectory["ego"].append(
            [float(sc.ego_position[0]), float(sc.ego_position[1]), float(sc.ego_heading)]
        )
        others = (
            np.concatenate([sc.position, sc.heading[:, None]], axis=1)
            if len(sc.heading)
            else np.empty((0, 3))
        )
        self.trajectory["others"].append(others.round(3).tolist())
        self.trajectory["shielded"].append(bool(shielded))

    def add(self, reward: float, step_info: dict[str, Any]) -> None:
        self.ret += reward
        self.ret_effi += float(step_info["reward_effi"])
        self.ret_comf += float(step_info["reward_comf"])
        self.cost += step_info["cost"]
        self.cost_drf += step_info["cost_drf"]
        self.cost_out += step_info["cost_out"]
        self.cost_col += step_info["cost_col"]
        self.speeds.append(step_info["speed"])
        self.crashed |= step_info["crashed"]
        self.offroad |= step_info["offroad"]
        self.distance = step_info["distance"]
        self.steps += 1

    def finish(self) -> None:
        self.wall_s = time.perf_counter() - self.t0

    def record(self, policy_stats: dict[str, float]) -> dict[str, Any]:
        info = self.info
        record: dict[str, Any] = {
            "seed": self.seed,
            "return": self.ret,
            "return_effi": self.ret_effi,
            "return_comf": self.ret_comf,
            "cost": self.cost,
            "cost_drf": self.cost_drf,
            "cost_out": self.cost_out,
            "cost_col": self.cost_col,
            "success": not (self.crashed or self.offroad),
            "crashed": self.crashed,
            "offroad": self.offroad,
            "steps": self.steps,
            "mean_speed": float(np.mean(self.speeds)) if self.speeds else 0.0,
            "distance": self.distance,
            "density_level": info["density_level"],
            "density_factor": info["density_factor"],
            "density_measured": info["density_measured"],
            "density_rho0": float(info["density_rho0"]),
            "simulator": info["simulator"],
            "wall_s": self.wall_s,
        }
        for name, values in info["traffic"].items():
            record[f"traffic_{name}"] = [float(v) for v in values]
        for key, value in policy_stats.items():
            record[f"policy_{key}"] = value
        if self.trajectory is not None:
            record["trajectory"] = self.trajectory  # cmd_eval moves it to trajectories.parquet
        return record


def _shielded(policy: Any, row: int) -> bool:
    """Whether the safety layer's shield chose row ``row``'s last action (False without a trace)."""
    trace = getattr(policy, "last_trace", None) or {}
    column = trace.get("shielded") if isinstance(trace, dict) else None
    return bool(column is not None and float(column[row]) > 0.5)


StepHook = Callable[[int, np.ndarray, np.ndarray, np.ndarray, float, dict[str, Any]], None]


def run_episode(
    env: Any, policy: Policy, seed: int, on_step: StepHook | None = None, record_poses: bool = False
) -> dict[str, Any]:
    """One episode of ``policy`` on ``env`` from ``reset(seed=seed)``; the per-episode record.

    The one episode loop: the harness, the crash and shield audits use it. ``on_step(t, obs,
    action, next_obs, reward, info)`` is called after each step with the observation the action was
    chosen on, the one it led to and the step's info (the audits read the policy's trace there).
    ``record_poses``: the record carries every vehicle's pose at reset and after each step."""
    obs, info = env.reset(seed=seed)
    policy.reset(seed=seed, info=info)
    rec = EpisodeRecorder(seed, info)
    if record_poses:
        rec.pose(env)
    done, t = False, 0
    while not done:
        action = policy.act(obs)
        next_obs, reward, terminated, truncated, step_info = env.step(action)
        rec.add(reward, step_info)
        if record_poses:
            rec.pose(env, _shielded(policy, 0))
        if on_step is not None:
            on_step(t, obs, np.asarray(action), next_obs, float(reward), step_info)
        obs, t = next_obs, t + 1
        done = terminated or truncated
    rec.finish()
    return rec.record(policy.episode_stats())


def run_episode_group(
    envs: Sequence[Any], policy: BatchPolicy, seeds: Sequence[int], record_poses: Sequence[bool] | None = None
) -> list[dict[str, Any]]:
    """``len(seeds)`` episodes in lockstep, episode ``i`` on ``envs[i]`` from ``reset(seed=seeds[i])``.

    Every step the policy acts once for all live episodes (a finished one drops out of the
    batch); records come back in ``seeds`` order and equal :func:`run_episode`'s in form.
    """
    if len(envs) < len(seeds):
        raise ValueError(f"{len(seeds)} episodes need as many envs, got {len(envs)}")
    first = [env.reset(seed=s) for env, s in zip(envs, seeds, strict=False)]
    infos = [info for _, info in first]
    obs = np.stack([o for o, _ in first])
    policy.reset(seeds=list(seeds), infos=infos)
    recs = [EpisodeRecorder(s, info) for s, info in zip(seeds, infos, strict=True)]
    poses = list(record_poses) if record_poses is not None else [False] * len(seeds)
    for i in np.flatnonzero(poses):
        recs[i].pose(envs[i])
    live = np.ones(len(seeds), dtype=bool)
    while live.any():
        actions = policy.act(obs, live)
        for row, i in enumerate(np.flatnonzero(live)):  # the trace's rows are the live episodes
            o, reward, terminated, truncated, step_info = envs[i].step(actions[i])
            recs[i].add(reward, step_info)
            if poses[i]:
                recs[i].pose(envs[i], _shielded(policy, row))
            obs[i] = o
            if terminated or truncated:
                live[i] = False
                recs[i].finish()
    return [rec.record(policy.episode_stats(i)) for i, rec in enumerate(recs)]
