"""Scaling past this machine, on paper: measured per-part costs, and a model of env steps/s.

``wmrmoe bench scaling [--preset cpu] [--seconds 120] [--runners 1,2] [--envs-per-runner 4]
[--learner-updates-per-s U] [--bandwidth-gbit 10] [--json] [--out FILE]`` trains (pipelined
sampling, learner updates on, the planner acting from the first measured step) with 1 and with 2
env runners on this machine and measures, per run:

- ``runner_steps_per_s`` *r*: env steps per second of one busy runner (steps / time the runners
  spent inside ``sample``);
- ``learner_updates_per_s`` *U*: learner updates per second of learning time;
- ``updates_per_env_step`` *k* = ``training_ratio / (batch_size x seq_len)`` (the method's);
- ``ingest_s_per_step``: the driver's time to take one env step of a fragment in (staging,
  episode ends, replay writes);
- ``sync_s``: the driver's time of one weight sync (state from the learner, ``ray.put``, the
  requests to the runners), against the number of runners; ``sync_apply_s``: one runner's time to
  apply the weights (measured directly on a runner);
- ``fragment_bytes_per_step`` and ``weights_bytes``: the pickled size of the sampled episodes per
  env step and of one weight sync's state, which a network of ``--bandwidth-gbit`` carries in the
  stated time;
- the measured env steps/s of training itself, the figure the model is checked against.

The model (docs/SCALING.md). Each runner has one fragment of ``F`` env steps in flight, so an
iteration of the driver takes in at most ``n`` fragments. The driver's time per iteration that takes
``m`` fragments is ``m F (k/U + c_in + beta/W) + s0 + s1 n + n omega/W`` (learning and ingest per
step, the sync's fixed and per-runner parts, the weights sent to each runner); runners supply
``n r`` steps/s. Steps/s is then ``min(n r, n F / tau(n))``: sampling-bound until the driver's
time per iteration of ``n`` fragments exceeds one fragment's sampling time, driver-bound after.
On one machine of ``C`` cores shared by the runners and the driver, the CPU adds
``C / (1/r + k/U + c_in)``. The learner saturates at ``n* = F / (r (F (k/U + c_in) + s1))``
roughly; a GPU learner's rate enters as ``--learner-updates-per-s``.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import sys
import time
from typing import Any

import numpy as np

RUNNERS_TABLE = (1, 2, 4, 8, 16, 32, 64, 128, 256)


def _measure(
    preset: str, runners: int, envs: int, fragment: int, seconds: float, warmup_steps: int
) -> dict[str, Any]:
    """Train with ``runners`` runners: warm up past the planner's start, then measure ``seconds``."""
    import ray

    from wmrmoe_ray.core.config import MethodConfig
    from wmrmoe_ray.envs import ENV_ID
    from wmrmoe_ray.rllib.algorithm import WMRMoEConfig

    start = max(MethodConfig.from_preset(preset).world_model.seq_len * 4, 1000)
    method = {"training": {"prefill_steps": start, "planner_start_steps": start, "router_start_steps": start}}
    cfg = (
        WMRMoEConfig()
        .environment(ENV_ID, env_config={})
        .env_runners(num_env_runners=runners, num_envs_per_env_runner=envs, rollout_fragment_length=fragment)
        .training(preset=preset, method=method, overlap_sampling=True, learner_threads=1)
        .learners(num_learners=0)
        .debugging(log_level="ERROR")
    )
    algo = cfg.build_algo()
    try:
        while algo._env_steps < start + warmup_steps:
            algo.train()
        busy0 = dict(algo._busy)
        steps0, updates0 = algo._env_steps, algo._updates_done
        rows = []
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            res = algo.train()
            rows.append({k.split("/", 1)[1]: float(v) for k, v in res.items() if k.startswith("wmrmoe/")})
        wall = time.perf_counter() - t0
        steps, updates = algo._env_steps - steps0, algo._updates_done - updates0
        runner_s = algo._busy["runner_s"] - busy0["runner_s"]
        learn_s = sum(r["learn_s"] for r in rows)
        syncs = [r["sync_s"] for r in rows if r["updates_this_iter"] > 0]
        state = algo.learner_group.get_state(components="learner/rl_module/default_policy")
        weights = {"rl_module": state["learner"]["rl_module"]}  # what a weight sync sends a runner
        weights_bytes = len(pickle.dumps(weights, protocol=5))
        apply_s = _sync_apply_s(algo, weights)
        frag_bytes = _fragment_bytes_per_step(algo)
        cfg_m = algo.method_cfg
        out = {
            "runners": runners,
            "envs_per_runner": envs,
            "fragment_steps": fragment * envs,
            "wall_s": wall,
            "env_steps": steps,
            "iterations": len(rows),
            "steps_per_s": steps / wall,
            "runner_steps_per_s": steps / max(runner_s, 1e-9),
            "learner_updates_per_s": updates / max(learn_s, 1e-9),
            "updates": updates,
            "updates_per_env_step": cfg_m.training.training_ratio
            / (cfg_m.world_model.batch_size * cfg_m.world_model.seq_len),
            "ingest_s_per_step": sum(r["ingest_s"] for r in rows) / max(steps, 1),
            "sync_s": float(np.median(syncs)) if syncs else 0.0,
            "sync_apply_s": apply_s,
            "fragments_per_iteration": steps / max(len(rows), 1) / (fragment * envs),
            "weights_bytes": weights_bytes,
            "fragment_bytes_per_step": frag_bytes,
            "other_driver_s_per_iter": float(
                np.median(
                    [r["iter_s"] - r["sample_s"] - r["learn_s"] - r["ingest_s"] - r["sync_s"] for r in rows]
                )
            ),
            "node": ray.get_runtime_context().get_node_id(),
        }
        return out
    finally:
        algo.stop()


def _sync_apply_s(algo: Any, weights: Any, repeats: int = 5) -> float:
    """One runner's time to apply a weight state: a ``set_state`` call's round trip less a no-op's."""
    import ray

    group = algo.env_runner_group
    group.fetch_ready_async_reqs(timeout_seconds=None)  # in-flight fragments out of the way
    actor = group._worker_manager._actors[group.healthy_env_runner_ids()[0]]
    ref = ray.put(weights)
    ray.get(actor.set_state.remote(ref))  # warm
    t_set, t_noop = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        ray.get(actor.set_state.remote(ref))
        t_set.append(time.perf_counter() - t)
        t = time.perf_counter()
        ray.get(actor.ping.remote())
        t_noop.append(time.perf_counter() - t)
    return max(0.0, float(np.median(t_set) - np.median(t_noop)))


def _fragment_bytes_per_step(algo: Any) -> float:
    """Pickled bytes per env step of one fragment as a runner returns it."""
    import ray

    group = algo.env_runner_group
    actor = group._worker_manager._actors[group.healthy_env_runner_ids()[0]]
    eps = ray.get(actor.sample.remote())
    steps = sum(len(e) for e in eps)
    return len(pickle.dumps(eps, protocol=5)) / max(steps, 1)


def model_parameters(m1: dict[str, Any], m2: dict[str, Any] | None) -> dict[str, float]:
    """The model's constants from the 1-runner (and, for the sync's per-runner part, 2-runner) run."""
    s1 = 0.0
    if m2 is not None:
        s1 = max(0.0, m2["sync_s"] - m1["sync_s"])
    return {
        "r": m1["runner_steps_per_s"],
        "k": m1["updates_per_env_step"],
        "U": m1["learner_updates_per_s"],
        "c_in": m1["ingest_s_per_step"],
        "s0": max(0.0, m1["sync_s"] - s1) + m1["other_driver_s_per_iter"],
        "s1": s1,
        "F": float(m1["fragment_steps"]),
        "beta": m1["fragment_bytes_per_step"],
        "omega": float(m1["weights_bytes"]),
    }


def predict(
    p: dict[str, float],
    n: int,
    *,
    U: float | None = None,
    bandwidth_bps: float = 1.25e9,
    cores: float | None = None,
) -> dict[str, float]:
    """Env steps/s with ``n`` runners (pure). ``U`` replaces the measured learner rate (a GPU
    learner's); ``cores`` adds the shared-CPU bound of one machine (None: a core per process)."""
    u = p["U"] if U is None else U
    per_step = p["k"] / u + p["c_in"] + p["beta"] / bandwidth_bps  # driver seconds per env step
    tau = n * p["F"] * per_step + p["s0"] + p["s1"] * n + n * p["omega"] / bandwidth_bps
    driver_bound = n * p["F"] / tau
    sampling_bound = n * p["r"]
    bounds = {"sampling": sampling_bound, "driver": driver_bound}
    if cores is not None:
        bounds["cpu"] = cores / (1.0 / p["r"] + p["k"] / u + p["c_in"])
    limit = min(bounds, key=lambda b: bounds[b])
    return {
        "runners": n,
        "steps_per_s": bounds[limit],
        "bound": limit,
    }


def saturation_runners(p: dict[str, float], U: float | None = None, bandwidth_bps: float = 1.25e9) -> int:
    """The smallest runner count at which the driver (learner) bound is below the sampling bound."""
    for n in range(1, 100_000):
        if predict(p, n, U=U, bandwidth_bps=bandwidth_bps)["bound"] == "driver":
            return n
    return 100_000


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="wmrmoe bench scaling", description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="cpu")
    p.add_argument("--seconds", type=float, default=120.0, help="measured training time per runner count")
    p.add_argument("--warmup-steps", type=int, default=2000, help="env steps after the planner's start")
    p.add_argument("--runners", default="1,2", help="runner counts measured here (default 1,2)")
    p.add_argument("--envs-per-runner", type=int, default=4)
    p.add_argument("--rollout-fragment-length", type=int, default=50)
    p.add_argument("--learner-updates-per-s", type=float, default=None, help="a GPU learner's rate")
    p.add_argument("--bandwidth-gbit", type=float, default=10.0, help="network between nodes (default 10)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--out", default=None, help="write the JSON here too")
    args = p.parse_args(argv)
    try:
        counts = sorted({int(x) for x in args.runners.split(",") if x.strip()})
    except ValueError:
        p.error(f"--runners {args.runners!r}: a comma-separated list of integers")
    if not counts or counts[0] < 1:
        p.error("--runners: at least one count, each >= 1")
    if args.seconds <= 0 or args.bandwidth_gbit <= 0:
        p.error("--seconds and --bandwidth-gbit must be positive")
    import ray
    import torch

    torch.set_num_threads(1)
    ray.init(include_dashboard=False, logging_level="ERROR", configure_logging=False)
    try:
        measured = []
        for n in counts:
            print(f"measuring {n} runner(s) for {args.seconds:.0f} s ...", file=sys.stderr, flush=True)
            measured.append(
                _measure(
                    args.preset,
                    n,
                    args.envs_per_runner,
                    args.rollout_fragment_length,
                    args.seconds,
                    args.warmup_steps,
                )
            )
    finally:
        ray.shutdown()
    by_n = {m["runners"]: m for m in measured}
    params = model_parameters(by_n[counts[0]], by_n.get(2) if counts[0] == 1 else None)
    bw = args.bandwidth_gbit * 1e9 / 8
    cores = float(os.cpu_count() or 1)
    check = [
        {
            "runners": m["runners"],
            "measured_steps_per_s": m["steps_per_s"],
            "predicted_here": predict(params, m["runners"], bandwidth_bps=bw, cores=cores)["steps_per_s"],
            "bound_here": predict(params, m["runners"], bandwidth_bps=bw, cores=cores)["bound"],
        }
        for m in measured
    ]
    table = [predict(params, n, bandwidth_bps=bw) for n in RUNNERS_TABLE]
    gpu = None
    if args.learner_updates_per_s:
        gpu = [predict(params, n, U=args.learner_updates_per_s, bandwidth_bps=bw) for n in RUNNERS_TABLE]
    result = {
        "preset": args.preset,
        "cpu_count": os.cpu_count(),
        "measured": measured,
        "parameters": params,
        "bandwidth_gbit": args.bandwidth_gbit,
        "check_here": check,
        "prediction": table,
        "saturation_runners": saturation_runners(params, bandwidth_bps=bw),
        "prediction_gpu_learner": gpu,
        "gpu_learner_updates_per_s": args.learner_updates_per_s,
        "saturation_runners_gpu": None
        if gpu is None
        else saturation_runners(params, U=args.learner_updates_per_s, bandwidth_bps=bw),
    }
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    for m in measured:
        print(
            f"{m['runners']} runner(s): {m['steps_per_s']:.1f} env steps/s training; "
            f"runner {m['runner_steps_per_s']:.1f} steps/s busy; "
            f"learner {m['learner_updates_per_s']:.2f} updates/s (k = {m['updates_per_env_step']:.4f}/step); "
            f"ingest {1e6 * m['ingest_s_per_step']:.0f} us/step; sync {1e3 * m['sync_s']:.1f} ms driver + "
            f"{1e3 * m['sync_apply_s']:.1f} ms on a runner; "
            f"{m['fragment_bytes_per_step']:.0f} B/step sampled, {m['weights_bytes'] / 1e6:.2f} MB per sync"
        )
    for c in check:
        err = 100.0 * (c["predicted_here"] - c["measured_steps_per_s"]) / c["measured_steps_per_s"]
        print(
            f"model here ({cores:.0f} cores shared), {c['runners']} runner(s): "
            f"{c['predicted_here']:.1f} predicted vs {c['measured_steps_per_s']:.1f} measured "
            f"({err:+.0f} %, {c['bound_here']}-bound)"
        )
    print(
        f"\nrunners | env steps/s (a core each, {args.bandwidth_gbit:g} Gbit/s) | bound"
        + (" | GPU learner" if gpu else "")
    )
    for i, row in enumerate(table):
        extra = f" | {gpu[i]['steps_per_s']:.0f} ({gpu[i]['bound']})" if gpu else ""
        print(f"{row['runners']:7d} | {row['steps_per_s']:10.0f} | {row['bound']}{extra}")
    print(f"the learner saturates from {result['saturation_runners']} runner(s)")
    if gpu:
        print(
            f"with a learner of {args.learner_updates_per_s:g} updates/s: "
            f"from {result['saturation_runners_gpu']} runner(s)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
