"""Collect highway CMDP episodes with the rule expert plus exploration noise, one Parquet row per step.

Behaviour policy (per episode, from a generator seeded by ``(seed, episode)``):

- the IDM-MOBIL rule expert on the real observation; in a fraction ``aggressive_prob`` of the
  episodes an *aggressive* variant of it (desired speed above the traffic's, short headway and jam
  gap, eager lane changes that accept hard braking of the new follower, no phantom follower), so
  that tailgating, cut-ins and the rear-end and side collisions they cause are in the data;
- plus Ornstein-Uhlenbeck noise on ``[a, delta]`` with a per-episode std drawn from ``noise_std``,
  scaled per action dimension by ``noise_scale`` (temporally correlated, so the ego actually drifts
  instead of jittering in place; steering noise is smaller because it integrates into heading);
- plus *bursts*: with probability ``burst_prob`` per step, a constant random action held for
  ``burst_len`` steps, half of them longitudinal only (``[a, 0]`` with ``a ~ U(0.3, 1)`` three times
  in four: speeding up into a leader, else ``U(-1, -0.3)``: braking in front of a follower), half
  swerves ``[U(-1, 1), U(-burst_steer, burst_steer)]`` (into neighbours or off the road). Bursts
  produce the collisions and departures that the cost head must learn; the rule expert alone
  almost never crashes.

Row layout (the world model's batch conventions, wmrmoe_ray/core/world_model.py): row ``t`` of an
episode holds ``o_t``; ``prev_action`` = ``a_{t-1}`` (zeros at ``t = 0``); ``reward``, ``cost`` and the
event flags received on arriving at ``o_t`` (zero at ``t = 0``); ``action`` = ``a_t`` taken at ``o_t``
(zeros on the last row); ``cont`` = 0 on a terminal row (collision or road departure), else 1;
``is_last`` marks the final row (terminal or truncated by the time limit).

``python -m wmrmoe_ray.offline.collect --steps 20000 --out data.parquet``
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from wmrmoe_ray.core.strict_config import ConfigError, check_interval, check_range, from_mapping, to_dict

SEED_STRIDE = 1_000_000  # episode seeds of collection seed s: s * SEED_STRIDE + split offset + i
HELDOUT_OFFSET = 500_000  # held-out episodes use a disjoint seed range
MAX_SEED = 999  # keeps every env seed below the evaluation seed base (1e9)


@dataclass(frozen=True)
class CollectConfig:
    """What to collect and with which behaviour policy (module docstring)."""

    densities: tuple[str, ...] = ("low", "medium", "high")  # cycled over episodes
    noise_std: tuple[float, float] = (0.05, 0.3)  # per-episode OU std range [normalised action]
    noise_scale: tuple[float, float] = (1.0, 0.3)  # per-dimension multiplier of the OU std [a, delta]
    noise_theta: float = 0.2  # OU mean reversion per step
    burst_prob: float = 0.03  # per-step probability to start a burst
    burst_len: tuple[int, int] = (5, 20)  # [steps] burst length range (inclusive)
    burst_steer: float = 0.4  # bound of a swerving burst's steering [normalised action]
    aggressive_prob: float = 0.5  # fraction of episodes driven by the aggressive rule expert
    aggressive_v0: tuple[float, float] = (30.0, 38.0)  # [m/s] its desired speed range
    aggressive_headway: tuple[float, float] = (0.1, 0.6)  # [s] its time headway range
    env: dict[str, Any] = field(default_factory=dict)  # CMDPConfig overrides, e.g. vehicles_count

    def validate(self) -> None:
        from wmrmoe_ray.envs.config import CMDPConfig

        if not self.densities:
            raise ConfigError("collect.densities is empty; give e.g. [low, medium, high].")
        for d in self.densities:
            CMDPConfig.from_dict(self.env, density=d)  # raises on a bad density or env key
        check_interval("collect.noise_std", self.noise_std, 0.0, 2.0)
        check_range("collect.noise_theta", self.noise_theta, 0.0, 1.0, lo_open=True)
        check_range("collect.burst_prob", self.burst_prob, 0.0, 1.0)
        check_range("collect.burst_steer", self.burst_steer, 0.0, 1.0)
        check_range("collect.aggressive_prob", self.aggressive_prob, 0.0, 1.0)
        check_interval("collect.aggressive_v0", self.aggressive_v0, 1.0, 60.0)
        check_interval("collect.aggressive_headway", self.aggressive_headway, 0.01, 5.0)
        for v in self.noise_scale:
            check_range("collect.noise_scale", v, 0.0, 2.0)
        check_interval("collect.burst_len", (float(self.burst_len[0]), float(self.burst_len[1])), 1.0, 1000.0)


def episode_seed(seed: int, index: int, heldout: bool) -> int:
    if not 0 <= seed <= MAX_SEED:
        raise ValueError(f"collection seed {seed} is out of range; use 0..{MAX_SEED}.")
    if not 0 <= index < HELDOUT_OFFSET:
        raise ValueError(f"episode index {index} is out of range 0..{HELDOUT_OFFSET - 1}.")
    return seed * SEED_STRIDE + (HELDOUT_OFFSET if heldout else 0) + index


class _Behaviour:
    """The collection's behaviour policy for one episode (module docstring): the (possibly
    aggressive) rule expert plus Ornstein-Uhlenbeck noise, with random bursts; ``in_burst`` says
    whether the last action was a burst's. Draws from ``rng`` in a fixed order per step."""

    def __init__(self, cfg: CollectConfig, expert: Any, rng: np.random.Generator, sigma: float) -> None:
        self.cfg, self.expert, self.rng = cfg, expert, rng
        self.scale = np.asarray(cfg.noise_scale) * sigma
        self.ou = np.zeros(2)
        self.burst_left, self.burst_action = 0, np.zeros(2)
        self.in_burst = False

    def reset(self, *, seed: int, info: dict[str, Any]) -> None:
        pass

    def episode_stats(self) -> dict[str, float]:
        return {}

    def act(self, obs: np.ndarray) -> np.ndarray:
        import torch

        cfg, rng = self.cfg, self.rng
        with torch.no_grad():
            rule = self.expert(torch.as_tensor(obs, dtype=torch.float32)).numpy().astype(np.float64)
        self.ou = (
            self.ou
            - cfg.noise_theta * self.ou
            + self.scale * np.sqrt(2 * cfg.noise_theta) * rng.standard_normal(2)
        )
        if self.burst_left == 0 and rng.random() < cfg.burst_prob:
            self.burst_left = int(rng.integers(cfg.burst_len[0], cfg.burst_len[1] + 1))
            if rng.random() < 0.5:  # swerve
                self.burst_action = np.array(
                    [rng.uniform(-1.0, 1.0), rng.uniform(-cfg.burst_steer, cfg.burst_steer)]
                )
            else:  # mostly speeding up into the leader, sometimes braking in front of the follower
                acc = rng.uniform(0.3, 1.0) if rng.random() < 0.75 else rng.uniform(-1.0, -0.3)
                self.burst_action = np.array([acc, 0.0])
        self.in_burst = self.burst_left > 0
        action = self.burst_action if self.in_burst else np.clip(rule + self.ou, -1.0, 1.0)
        self.burst_left = max(self.burst_left - 1, 0)
        return action


def run_episode(
    cfg: CollectConfig, seed: int, index: int, heldout: bool, env_seed: int | None = None
) -> list[dict[str, Any]]:
    """One episode under the behaviour policy; rows as in the module docstring.

    ``env_seed`` replaces :func:`episode_seed` as the env's seed (``wm-check --policy`` passes
    evaluation seeds, wmrmoe_ray/eval/seeds.py); the behaviour noise still follows ``(seed, index)``.
    The steps go through the harness's one episode loop (:func:`wmrmoe_ray.eval.episode.run_episode`).
    """
    import torch

    from wmrmoe_ray.core.rule_expert import RuleExpert, RuleExpertConfig, exploring_rule_config
    from wmrmoe_ray.envs.highway_cmdp import HighwayCMDPEnv
    from wmrmoe_ray.eval.episode import run_episode as run_one

    torch.set_num_threads(1)
    density = cfg.densities[index % len(cfg.densities)]
    env = HighwayCMDPEnv(config={**cfg.env, "density": density})
    env_seed = episode_seed(seed, index, heldout) if env_seed is None else int(env_seed)
    rng = np.random.default_rng([seed, index, int(heldout)])
    sigma = float(rng.uniform(*cfg.noise_std))
    aggressive = bool(rng.random() < cfg.aggressive_prob)
    rule_cfg = RuleExpertConfig()
    if aggressive:
        rule_cfg = exploring_rule_config(
            rule_cfg,
            v0=float(rng.uniform(*cfg.aggressive_v0)),
            time_wanted=float(rng.uniform(*cfg.aggressive_headway)),
            distance_wanted=float(rng.uniform(5.5, 8.0)),
            gain_threshold=0.0,
            b_safe=float(rng.uniform(4.0, 9.0)),
            overlap_margin=0.0,
            assume_unseen_follower=False,
        )
    behaviour = _Behaviour(cfg, RuleExpert(env.layout, rule_cfg), rng, sigma)
    base = {
        "split": "heldout" if heldout else "train",
        "episode": env_seed,
        "density": density,
        "noise_std": sigma,
        "aggressive": aggressive,
        "simulator": env.cmdp.simulator,
    }
    rows: list[dict[str, Any]] = []
    last: dict[str, Any] = {"prev_action": np.zeros(2), "reward": 0.0, "info": {}}

    def row(t: int, obs: np.ndarray, action: np.ndarray, **extra: Any) -> dict[str, Any]:
        info = last["info"]
        return {
            **base,
            "t": t,
            "obs": obs.astype(np.float32).tolist(),
            "prev_action": last["prev_action"].astype(np.float32).tolist(),
            "action": action.astype(np.float32).tolist(),
            "reward": last["reward"],
            "cost": float(info.get("cost", 0.0)),
            "cost_drf": float(info.get("cost_drf", 0.0)),
            "crashed": bool(info.get("crashed", False)),
            "offroad": bool(info.get("offroad", False)),
            **extra,
        }

    def on_step(t: int, obs: Any, action: Any, nxt: Any, reward: float, info: dict[str, Any]) -> None:
        rows.append(
            row(t, obs, action, is_first=t == 0, is_last=False, cont=1.0, burst=bool(behaviour.in_burst))
        )
        last.update(prev_action=action, reward=reward, info=info)
        last["next_obs"], last["t"] = nxt, t + 1

    run_one(env, behaviour, env_seed, on_step)
    terminated = bool(last["info"]["crashed"] or last["info"]["offroad"])
    rows.append(
        row(
            last["t"],
            last["next_obs"],
            np.zeros(2),
            is_first=False,
            is_last=True,
            cont=0.0 if terminated else 1.0,
            burst=False,
        )
    )
    env.close()
    return rows


def _run_many(args: tuple[CollectConfig, int, list[int], bool]) -> list[list[dict[str, Any]]]:
    cfg, seed, indices, heldout = args
    return [run_episode(cfg, seed, i, heldout) for i in indices]


def collect(
    cfg: CollectConfig,
    steps: int,
    seed: int = 0,
    heldout: bool = False,
    workers: int = 1,
    progress: bool = True,
) -> list[list[dict[str, Any]]]:
    """Episodes in index order until they hold at least ``steps`` transitions (rows - 1 each).

    The result does not depend on ``workers``: episodes run in waves, and those past the first
    index where the total reaches ``steps`` are dropped.
    """
    from tqdm import tqdm

    episodes: list[list[dict[str, Any]]] = []
    total, nxt = 0, 0
    bar = tqdm(total=steps, desc="collect " + ("heldout" if heldout else "train"), disable=not progress)
    pool = ProcessPoolExecutor(workers) if workers > 1 else None
    try:
        while total < steps:
            wave = max(workers, 1) * 2
            chunks = [[nxt + w + k * workers for k in range(2)] for w in range(workers)]
            nxt += wave
            if pool is None:
                results = [_run_many((cfg, seed, c, heldout)) for c in chunks]
            else:
                results = list(pool.map(_run_many, [(cfg, seed, c, heldout) for c in chunks]))
            by_index = sorted(
                (i, ep) for c, eps in zip(chunks, results, strict=True) for i, ep in zip(c, eps, strict=True)
            )
            for _, ep in by_index:
                if total >= steps:
                    break
                episodes.append(ep)
                total += len(ep) - 1
                bar.update(len(ep) - 1)
    finally:
        bar.close()
        if pool is not None:
            pool.shutdown()
    return episodes


def write_episodes(path: Path, episodes: list[list[dict[str, Any]]]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows = [row for ep in episodes for row in ep]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    pq.write_table(pa.Table.from_pylist(rows), tmp)
    tmp.replace(path)


def summarise(episodes: list[list[dict[str, Any]]]) -> dict[str, Any]:
    n = len(episodes)
    crashed = sum(ep[-1]["crashed"] for ep in episodes)
    offroad = sum(ep[-1]["offroad"] and not ep[-1]["crashed"] for ep in episodes)
    return {
        "episodes": n,
        "steps": sum(len(ep) - 1 for ep in episodes),
        "collisions": int(crashed),
        "road_departures": int(offroad),
        "mean_length": float(np.mean([len(ep) - 1 for ep in episodes])) if n else 0.0,
    }


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m wmrmoe_ray.offline.collect", description=__doc__.splitlines()[0]
    )
    p.add_argument("--steps", type=int, required=True, help="transitions to collect (whole episodes)")
    p.add_argument("--out", required=True, help="Parquet file to write")
    p.add_argument("--seed", type=int, default=0, help=f"collection seed 0..{MAX_SEED} (default: 0)")
    p.add_argument("--heldout", action="store_true", help="use the held-out seed range")
    p.add_argument("--workers", type=int, default=1, help="processes (default: 1)")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.steps < 1:
        p.error("--steps must be >= 1")
    if not 0 <= args.seed <= MAX_SEED:
        p.error(f"--seed must lie in 0..{MAX_SEED}")
    if args.workers < 1:
        p.error("--workers must be >= 1")
    out = Path(args.out)
    if out.exists() and not args.overwrite:
        p.error(f"{out} exists; pass --overwrite to replace it")
    cfg = from_mapping(CollectConfig, {})
    t0 = time.perf_counter()
    eps = collect(cfg, args.steps, args.seed, args.heldout, args.workers, not args.no_progress)
    write_episodes(out, eps)
    print({**summarise(eps), "wall_s": round(time.perf_counter() - t0, 1), "config": to_dict(cfg)})
    return 0


if __name__ == "__main__":
    sys.exit(main())
