"""Fan evaluation episodes out over Ray actors and collect their records.

Each actor (one CPU) builds the policy once and one env per density, then runs episodes on request;
results stream back in completion order with a progress bar. Records are plain dicts, so the
tables are rebuilt from the saved Parquet file, never from logs.

A policy with a batched form (a trained checkpoint: one planning call for many envs costs far less
than as many single calls, docs/PLANNER.md) runs in *groups*: ``batch`` episodes of one density
stepped in lockstep by one actor. Groups are cut in the driver from the task list alone, so the
records do not depend on the number of workers or on scheduling.
"""

from __future__ import annotations

import json
import socket
import sys
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from wmrmoe_ray.envs.config import CMDPConfig
from wmrmoe_ray.eval.policies import PolicySpec
from wmrmoe_ray.eval.seeds import eval_seeds

# episodes per group for batched policies (docs/EXPERIMENTS.md "Planner latency": B = 8 costs 3.1x B = 1)
DEFAULT_BATCH = 8


@dataclass(frozen=True)
class EpisodeTask:
    env_config: dict[str, Any]
    seed: int
    index: int
    record_poses: bool = False  # the record carries every vehicle's pose per step (--record-trajectories)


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
        record = run_episode(self._envs[key], self._policies[key], task.seed, record_poses=task.record_poses)
        return self._label(record, task)

    def run_group(self, tasks: Sequence[EpisodeTask]) -> list[dict[str, Any]]:
        """Episodes of one env config in lockstep through the policy's batched form."""
        from wmrmoe_ray.envs.highway_cmdp import HighwayCMDPEnv
        from wmrmoe_ray.eval.episode import run_episode_group

        key = json.dumps(tasks[0].env_config, sort_keys=True)
        if any(json.dumps(t.env_config, sort_keys=True) != key for t in tasks):
            raise ValueError("a group's episodes must share one env config")
        gkey = f"group:{key}"
        cfg = CMDPConfig.from_dict(tasks[0].env_config)
        envs = self._envs.setdefault(gkey, [])
        while len(envs) < len(tasks):
            envs.append(HighwayCMDPEnv(cfg))
        if gkey not in self._policies:
            policy = self.policy_spec.build_batch(cfg)
            if policy is None:
                raise ValueError(f"policy {self.policy_spec.label} has no batched form")
            self._policies[gkey] = policy
        records = run_episode_group(
            envs, self._policies[gkey], [t.seed for t in tasks], [t.record_poses for t in tasks]
        )
        return [self._label(r, t) for r, t in zip(records, tasks, strict=True)]

    def _label(self, record: dict[str, Any], task: EpisodeTask) -> dict[str, Any]:
        record["policy"] = self.policy_spec.label
        record["episode"] = task.index
        record["host"] = socket.gethostname()
        try:
            import ray

            record["node_id"] = ray.get_runtime_context().get_node_id()
        except Exception:  # not inside Ray
            record["node_id"] = ""
        return record


def make_tasks(
    configs: Sequence[CMDPConfig], episodes: int, seed_bank: int, record_first: int = 0
) -> list[EpisodeTask]:
    """Episodes ``0..episodes-1`` of every config, on the same evaluation seeds; the first
    ``record_first`` of each config record every vehicle's pose per step."""
    seeds = eval_seeds(episodes, seed_bank)
    tasks = []
    for i, seed in enumerate(seeds):  # interleave densities so partial progress covers all
        for cfg in configs:
            tasks.append(
                EpisodeTask(env_config=cfg.to_dict(), seed=seed, index=i, record_poses=i < record_first)
            )
    return tasks


def make_groups(tasks: Sequence[EpisodeTask], batch: int) -> list[list[EpisodeTask]]:
    """Cut ``tasks`` into groups of at most ``batch`` episodes sharing one env config.

    Within a config, groups are consecutive in task order; groups of different configs are
    interleaved (as the tasks are), so partial progress covers every density.
    """
    if batch < 1:
        raise ValueError(f"batch {batch}: give at least 1 episode per group")
    per_cfg: dict[str, list[EpisodeTask]] = {}
    for t in tasks:
        per_cfg.setdefault(json.dumps(t.env_config, sort_keys=True), []).append(t)
    chunked = [[ts[i : i + batch] for i in range(0, len(ts), batch)] for ts in per_cfg.values()]
    groups = []
    for j in range(max((len(c) for c in chunked), default=0)):
        groups.extend(c[j] for c in chunked if j < len(c))
    return groups


def job_key(job: EpisodeTask | Sequence[EpisodeTask]) -> str:
    """A job's identity (its episodes' env configs, seeds and indices): what a partial file records."""
    tasks = job if isinstance(job, list | tuple) else [job]
    return json.dumps(
        [[json.dumps(t.env_config, sort_keys=True), t.seed, t.index] for t in tasks], sort_keys=True
    )


def run_tasks(
    policy: PolicySpec,
    tasks: Sequence[EpisodeTask],
    workers: int,
    progress: bool = True,
    batch: int = 1,
    *,
    done: dict[str, list[dict[str, Any]]] | None = None,
    on_job: Callable[[str, list[dict[str, Any]]], None] | None = None,
    max_job_retries: int = 3,
    worker_cls: type = EpisodeWorker,
) -> list[dict[str, Any]]:
    """Run ``tasks`` on ``workers`` Ray actors (Ray must be initialised).

    ``batch`` > 1 runs a policy that has a batched form in groups of that many episodes
    (module docstring); other policies run episode by episode whatever ``batch`` is. Jobs (groups or
    single episodes) are cut from ``tasks`` alone, so their keys (:func:`job_key`) are the same in
    every run: ``done`` (key -> records, from an interrupted run) are not run again, and ``on_job``
    is called with each job's records as it finishes (to write them at once). An actor that dies
    (a lost node, a killed process) is replaced and its job runs again on the new one, at most
    ``max_job_retries`` times per job; episodes are seeded, so the records are the same.
    """
    import ray
    from ray.exceptions import RayActorError
    from tqdm import tqdm

    actor_cls = ray.remote(num_cpus=1, scheduling_strategy="SPREAD")(worker_cls)
    policy = policy.with_payload()  # actors on other nodes get the checkpoint through Ray, not a path
    if batch > 1 and policy.batches:
        jobs: list[Any] = make_groups(tasks, batch)
        method = "run_group"
    else:
        jobs = list(tasks)
        method = "run"
    done = dict(done or {})
    records: list[dict[str, Any]] = [r for key in map(job_key, jobs) if key in done for r in done[key]]
    pending = deque(j for j, job in enumerate(jobs) if job_key(job) not in done)
    actors = [actor_cls.remote(policy) for _ in range(max(1, min(workers, len(pending))))]
    idle = list(actors)
    inflight: dict[Any, tuple[Any, int]] = {}
    retries: dict[int, int] = {}
    successes = sum(bool(rec["success"]) for rec in records)
    bar = tqdm(
        total=len(tasks),
        initial=len(records),
        desc=f"eval {policy.label}",
        unit="ep",
        file=sys.stderr,
        disable=not progress,
        dynamic_ncols=True,
    )
    t0, fresh = time.perf_counter(), 0
    try:
        while pending or inflight:
            while idle and pending:
                actor, j = idle.pop(), pending.popleft()
                inflight[getattr(actor, method).remote(jobs[j])] = (actor, j)
            (ref,), _ = ray.wait(list(inflight), num_returns=1)
            actor, j = inflight.pop(ref)
            try:
                result = ray.get(ref)
            except RayActorError as exc:
                retries[j] = retries.get(j, 0) + 1
                if retries[j] > max_job_retries:
                    raise RuntimeError(
                        f"evaluation job {j} lost its actor {retries[j]} times (last: {exc}); stopping. "
                        "Finished episodes are kept (wmrmoe eval --resume continues)."
                    ) from None
                lost = len(jobs[j]) if method == "run_group" else 1
                print(
                    f"eval: an actor died ({type(exc).__name__}); its {lost} episode(s) run again on a "
                    "new actor",
                    file=sys.stderr,
                )
                actors.remove(actor)
                replacement = actor_cls.remote(policy)
                actors.append(replacement)
                idle.append(replacement)
                pending.appendleft(j)
                continue
            idle.append(actor)
            finished = result if isinstance(result, list) else [result]
            if on_job is not None:
                on_job(job_key(jobs[j]), finished)
            records.extend(finished)
            fresh += len(finished)
            successes += sum(bool(rec["success"]) for rec in finished)
            bar.update(len(finished))
            bar.set_postfix(
                SR=f"{100.0 * successes / len(records):.1f}%",
                eps_per_s=f"{fresh / (time.perf_counter() - t0):.2f}",
            )
    finally:
        bar.close()
        for actor in actors:
            ray.kill(actor)
    records.sort(key=lambda r: (str(r["density_level"]), r["episode"]))
    return records
