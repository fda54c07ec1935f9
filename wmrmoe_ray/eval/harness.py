"""Fan evaluation episodes out over Ray actors and collect their records.

Each actor (one CPU) builds the policy once and one env per density, then runs episodes on request;
results stream back in completion order with a progress bar. Records are plain dicts, so the
tables are rebuilt from the saved Parquet file, never from logs.
"""

from __future__ import annotations

import json
import socket
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from wmrmoe_ray.envs.config import CMDPConfig
from wmrmoe_ray.eval.policies import PolicySpec
from wmrmoe_ray.eval.seeds import eval_seeds


@dataclass(frozen=True)
class EpisodeTask:
    env_config: dict[str, Any]
    seed: int
    index: int


class EpisodeWorker:
    """Ray actor body: one policy, one env per distinct env config."""

    def __init__(self, policy: PolicySpec) -> None:
        import torch

        import wmrmoe_ray  # noqa: F401  (registers the env id inside the worker process)

        torch.set_num_threads(1)
        self.policy_spec = policy
        self._envs: dict[str, Any] = {}
        self._policies: dict[str, Any] = {}

    def run(self, task: EpisodeTask) -> dict[str, Any]:
        from wmrmoe_ray.envs.highway_cmdp import HighwayCMDPEnv
        from wmrmoe_ray.eval.episode import run_episode

        key = json.dumps(task.env_config, sort_keys=True)
        if key not in self._envs:
            cfg = CMDPConfig.from_dict(task.env_config)
            self._envs[key] = HighwayCMDPEnv(cfg)
            self._policies[key] = self.policy_spec.build(cfg)
        record = run_episode(self._envs[key], self._policies[key], task.seed)
        record["policy"] = self.policy_spec.label
        record["episode"] = task.index
        record["host"] = socket.gethostname()
        try:
            import ray

            record["node_id"] = ray.get_runtime_context().get_node_id()
        except Exception:  # not inside Ray
            record["node_id"] = ""
        return record


def make_tasks(configs: Sequence[CMDPConfig], episodes: int, seed_bank: int) -> list[EpisodeTask]:
    """Episodes ``0..episodes-1`` of every config, on the same evaluation seeds."""
    seeds = eval_seeds(episodes, seed_bank)
    tasks = []
    for i, seed in enumerate(seeds):  # interleave densities so partial progress covers all
        for cfg in configs:
            tasks.append(EpisodeTask(env_config=cfg.to_dict(), seed=seed, index=i))
    return tasks


def run_tasks(
    policy: PolicySpec, tasks: Sequence[EpisodeTask], workers: int, progress: bool = True
) -> list[dict[str, Any]]:
    """Run ``tasks`` on ``workers`` Ray actors (Ray must be initialised)."""
    import ray
    from ray.util import ActorPool
    from tqdm import tqdm

    actor_cls = ray.remote(num_cpus=1, scheduling_strategy="SPREAD")(EpisodeWorker)
    actors = [actor_cls.remote(policy) for _ in range(workers)]
    pool = ActorPool(actors)
    records: list[dict[str, Any]] = []
    successes = 0
    bar = tqdm(
        total=len(tasks),
        desc=f"eval {policy.label}",
        unit="ep",
        file=sys.stderr,
        disable=not progress,
        dynamic_ncols=True,
    )
    t0 = time.perf_counter()
    try:
        for rec in pool.map_unordered(lambda a, t: a.run.remote(t), list(tasks)):
            records.append(rec)
            successes += bool(rec["success"])
            bar.update(1)
            bar.set_postfix(
                SR=f"{100.0 * successes / len(records):.1f}%",
                eps_per_s=f"{len(records) / (time.perf_counter() - t0):.2f}",
            )
    finally:
        bar.close()
        for actor in actors:
            ray.kill(actor)
    records.sort(key=lambda r: (str(r["density_level"]), r["episode"]))
    return records
