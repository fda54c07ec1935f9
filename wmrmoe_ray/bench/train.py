"""Training-system benchmark: sampling throughput, planner share, learner speed, memory.

``wmrmoe bench train [--preset cpu] [--seconds 60] [--json]`` measures, on this machine:

- env steps/s of sampling with 1 and with 2 env runners (planning from the first step, no learner
  updates, so that the two figures compare sampling alone), and their ratio, in two modes:
  ``rounds`` (every runner samples one fragment, the driver waits for all: ``wmrmoe train
  --no-overlap-sampling`` and the ``WMRMoEConfig`` default) and ``pipelined`` (every runner always
  has one fragment request in flight and is asked again as soon as it returns: ``wmrmoe train``'s
  default); per mode, the runners' busy fraction (time inside ``sample()`` / (runners x wall
  time)) shows how much of the shortfall from 2x is waiting rather than slower sampling;
- with ``--mode interleaved`` (or ``all``), the pipelined figures again, measured in alternating
  1-runner and 2-runner phases on the same two runners (:func:`interleaved`), so that the machine's
  drift over minutes does not enter the ratio;
- with ``--envs-per-runner E`` (E > 1), also env steps/s of one runner stepping E envs, whose
  module plans for all of them in one batched call, against one runner with one env (rounds mode);
- the planner's share of sampling time (time inside ``Agent.step`` / wall time of ``sample()``);
- learner updates/s on replayed ``B x T`` batches (local learner, this process), on one torch
  thread by default (``wmrmoe train``'s default); ``--learner-threads 1,2`` measures each count in
  alternation (two rounds), ``--mode learner`` this figure and replay memory only;
- peak resident memory of one env runner process and of the learner process;
- replay memory per stored env step, measured on a 100 000-step buffer, and the 1 000 000-step
  figure it implies.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from typing import Any

import numpy as np


def _config(preset: str, runners: int, method: dict[str, Any], envs: int = 1) -> Any:
    from wmrmoe_ray.envs import ENV_ID
    from wmrmoe_ray.rllib.algorithm import WMRMoEConfig

    return (
        WMRMoEConfig()
        .environment(ENV_ID, env_config={})
        .env_runners(num_env_runners=runners, num_envs_per_env_runner=envs, rollout_fragment_length=50)
        .training(preset=preset, method=method)
        .debugging(log_level="ERROR")
    )


NO_UPDATES = {"training": {"prefill_steps": 10**9, "planner_start_steps": 10**9}}


def _fragment(r: Any) -> tuple[float, int, float, float]:
    """On an env runner: sample one fragment, planning every step; (seconds, env steps, seconds in
    the planner, peak RSS MB)."""
    r.module.force_mode = "plan"  # plan from the first step (weights do not change the cost)
    a0 = r.module.act_seconds
    t0 = time.perf_counter()
    eps = r.sample()
    dt = time.perf_counter() - t0
    return dt, sum(len(e) for e in eps), r.module.act_seconds - a0, _peak_rss_mb()


def _pipelined(group: Any, seconds: float, runner_ids: list[int] | None = None) -> dict[str, Any]:
    """Pipelined sampling on ``group`` (or only ``runner_ids``) for ``seconds``: each runner is asked
    for its next fragment as soon as one returns. The rate is the sum over runners of (steps
    returned / time from the start to its last return); fragments still in flight at the end are
    drained uncounted, so they neither count nor stretch the clock. A phase lasts ``seconds`` and
    at least until every asked runner has returned one fragment (on a loaded machine a short phase
    could otherwise end with a runner that has returned nothing, and no rate for it)."""
    from wmrmoe_ray.rllib.algorithm import fetch_first_ready

    per: dict[int, list[float]] = {}  # runner id -> [steps, time of its last return]
    steps, act, busy, rss = 0, 0.0, 0.0, 0.0
    asked = len(runner_ids) if runner_ids is not None else len(group.healthy_env_runner_ids())
    t0 = time.perf_counter()
    cap = 10.0 * seconds + 120.0  # a runner that never returns ends the phase here
    while (elapsed := time.perf_counter() - t0) < seconds or (len(per) < asked and elapsed < cap):
        for rid, (dt, n, a, r) in fetch_first_ready(group, _fragment, "bench", runner_ids=runner_ids):
            steps, act, busy, rss = steps + n, act + a, busy + dt, max(rss, r)
            got = per.setdefault(rid, [0.0, 0.0])
            got[0] += n
            got[1] = time.perf_counter() - t0
    wall = time.perf_counter() - t0
    group.fetch_ready_async_reqs(tags="bench", timeout_seconds=None)
    return {
        "env_steps": steps,
        "wall_s": wall,
        "steps_per_s": sum(n / t for n, t in per.values() if t > 0),
        "act_s": act,
        "busy_s": busy,
        "runner_peak_rss_mb": rss,
        "runners_returned": len(per),
    }


def sampling(
    preset: str, runners: int, seconds: float, mode: str = "rounds", envs: int = 1
) -> dict[str, float]:
    """Env steps/s of sampling alone with ``runners`` env runners (the module plans every step).

    ``mode="rounds"``: one fragment per runner per round, the next round when all are back.
    ``mode="pipelined"``: each runner is asked for its next fragment as soon as one returns; the
    rate is the sum over runners of (steps returned / time from the start to its last return), so
    fragments still in flight at the end neither count nor stretch the clock.
    """
    if mode not in ("rounds", "pipelined"):
        raise ValueError(f"mode={mode!r}: choose 'rounds' or 'pipelined'")
    algo = _config(preset, runners, NO_UPDATES, envs).build_algo()
    try:
        group = algo.env_runner_group

        group.foreach_env_runner(_fragment, local_env_runner=False)  # warm-up (env creation, first plans)
        if mode == "rounds":
            steps, act, busy, rss = 0, 0.0, 0.0, 0.0
            t0 = time.perf_counter()
            while time.perf_counter() - t0 < seconds:
                for dt, n, a, r in group.foreach_env_runner(_fragment, local_env_runner=False):
                    steps, act, busy, rss = steps + n, act + a, busy + dt, max(rss, r)
            wall = time.perf_counter() - t0
            rate = steps / wall
        else:
            got = _pipelined(group, seconds)
            steps, wall, rate = got["env_steps"], got["wall_s"], got["steps_per_s"]
            act, busy, rss = got["act_s"], got["busy_s"], got["runner_peak_rss_mb"]
        return {
            "runners": runners,
            "envs_per_runner": envs,
            "mode": mode,
            "env_steps": steps,
            "wall_s": wall,
            "steps_per_s": rate,
            "planner_share": act / busy,
            "runner_busy_fraction": busy / (runners * wall),
            "runner_peak_rss_mb": rss,
        }
    finally:
        algo.stop()


def interleaved(preset: str, seconds: float, rounds: int = 3) -> dict[str, Any]:
    """Pipelined sampling with 1 and with 2 env runners in alternating phases on the same runners.

    The sequential modes measure 1 runner, then 2, a minute or more apart; this machine's speed
    drifts on that scale (the 1-runner figure read 16 to 21 env steps/s within one hour), which
    moves their ratio as much as the runners' own scaling does. Here one algorithm holds two
    runners and runs ``rounds`` rounds of a 1-runner phase (one runner asked, the other idle) and a
    2-runner phase, ``seconds / rounds`` each, in the order 1-2, 2-1, 1-2, ... (so a steady drift
    does not favour either) and with the lone runner alternating between the two. Each figure is
    the steps/s over all its phases (per phase: the sum over runners of steps returned / time from
    the phase's start to the runner's last return; in-flight fragments are drained between phases,
    uncounted). The per-round ratios show the spread that remains.
    """
    if rounds < 1:
        raise ValueError(f"rounds={rounds}: give at least 1")
    phase_s = seconds / rounds
    algo = _config(preset, 2, NO_UPDATES).build_algo()
    try:
        group = algo.env_runner_group
        group.foreach_env_runner(_fragment, local_env_runner=False)  # warm-up, both runners
        ids = group.healthy_env_runner_ids()

        per_round, phases = [], []  # phases: per round, {runners: that phase's figures}
        for i in range(rounds):
            lone = [ids[i % len(ids)]]
            order = (lone, ids) if i % 2 == 0 else (ids, lone)
            got = {len(p): _pipelined(group, phase_s, runner_ids=p) for p in order}
            phases.append(got)
            per_round.append(
                {
                    "steps_per_s_1": got[1]["steps_per_s"],
                    "steps_per_s_2": got[2]["steps_per_s"],
                    "ratio": got[2]["steps_per_s"] / max(got[1]["steps_per_s"], 1e-9),
                    "lone_runner": lone[0],
                    "runners_returned_1": got[1]["runners_returned"],
                    "runners_returned_2": got[2]["runners_returned"],
                }
            )

        def figure(k: int) -> dict[str, float]:
            ph = [got[k] for got in phases]
            wall = sum(p["wall_s"] for p in ph)
            busy = sum(p["busy_s"] for p in ph)
            return {
                "runners": k,
                "envs_per_runner": 1,
                "mode": "interleaved",
                "env_steps": sum(p["env_steps"] for p in ph),
                "wall_s": wall,
                "steps_per_s": sum(p["steps_per_s"] * p["wall_s"] for p in ph) / wall,
                "planner_share": sum(p["act_s"] for p in ph) / max(busy, 1e-9),
                "runner_busy_fraction": busy / (k * wall),
                "runner_peak_rss_mb": max(p["runner_peak_rss_mb"] for p in ph),
            }

        one, two = figure(1), figure(2)
        return {
            "sampling_1_runner": one,
            "sampling_2_runners": two,
            "speedup_2_over_1": two["steps_per_s"] / one["steps_per_s"],
            "rounds": per_round,
        }
    finally:
        algo.stop()


def learner(preset: str, seconds: float, threads: int = 1, device: str = "cpu") -> dict[str, Any]:
    import torch
    from ray.rllib.policy.sample_batch import SampleBatch

    from wmrmoe_ray.core.config import MethodConfig
    from wmrmoe_ray.envs.highway_cmdp import HighwayCMDPEnv
    from wmrmoe_ray.rllib.episodes import replay_columns
    from wmrmoe_ray.rllib.replay import SequenceReplay

    cfg = MethodConfig.from_preset(preset)
    wm = cfg.world_model
    before = torch.get_num_threads()
    config = _config(preset, 0, {}).training(learner_threads=threads)
    if device == "cuda":  # the local learner (num_learners=0) on the driver's GPU
        config = config.learners(num_gpus_per_learner=1)
    algo = config.build_algo()
    try:
        replay = SequenceReplay(20_000, wm.obs_dim, wm.action_dim, replay_columns())
        env = HighwayCMDPEnv()
        rng = np.random.default_rng(0)
        while len(replay) < 5 * wm.seq_len:  # real env rows under random actions
            obs, _ = env.reset(seed=int(rng.integers(1 << 30)))
            rows: dict[str, list[Any]] = {k: [] for k in replay.spec}
            prev, done, first = np.zeros(2, np.float32), False, True
            rew = cost = 0.0
            while True:
                for k in replay.spec:
                    rows[k].append(np.zeros(replay.spec[k][0], np.float32))
                rows["obs"][-1], rows["prev_action"][-1] = obs, prev
                rows["reward"][-1], rows["cost"][-1] = np.float32(rew), np.float32(cost)
                rows["is_first"][-1] = np.bool_(first)
                rows["cont"][-1] = np.float32(1.0)
                if done:
                    break
                prev = rng.uniform(-1, 1, 2).astype(np.float32) * [1.0, 0.1]
                obs, rew, term, trunc, info = env.step(prev)
                cost, done, first = info["cost"], term or trunc, False
            rows["cont"][-1] = np.float32(0.0 if term else 1.0)
            replay.add_episode({k: np.stack(v) for k, v in rows.items()})
        batch = SampleBatch(replay.sample(wm.batch_size, wm.seq_len)).as_multi_agent()
        algo.learner_group.update(batch=batch)  # warm-up
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            batch = SampleBatch(replay.sample(wm.batch_size, wm.seq_len)).as_multi_agent()
            algo.learner_group.update(batch=batch)
            n += 1
        wall = time.perf_counter() - t0
        return {
            "updates": n,
            "wall_s": wall,
            "threads": threads,
            "device": device,
            "updates_per_s": n / wall,
            "replayed_steps_per_update": wm.batch_size * wm.seq_len,
            "learner_peak_rss_mb": _peak_rss_mb(),
        }
    finally:
        algo.stop()
        torch.set_num_threads(before)


def replay_memory(steps: int = 100_000) -> dict[str, float]:
    from wmrmoe_ray.core.layout import ACTION_DIM, DEFAULT_LAYOUT
    from wmrmoe_ray.rllib.episodes import replay_columns
    from wmrmoe_ray.rllib.replay import SequenceReplay

    before = _current_rss_mb()
    rb = SequenceReplay(steps, DEFAULT_LAYOUT.obs_dim, ACTION_DIM, replay_columns())
    ep = {k: np.ones((200, *shape), dtype=dt) for k, (shape, dt) in rb.spec.items()}
    ep["is_first"][:] = False
    ep["is_first"][0] = True
    while rb.steps_added < steps:
        rb.add_episode(ep)
    after = _current_rss_mb()
    per_step = rb.nbytes / steps
    return {
        "steps": steps,
        "bytes_per_step": per_step,
        "rss_delta_mb": after - before,
        "rss_bytes_per_step": (after - before) * 2**20 / steps,
        "implied_1m_steps_mib": per_step * 1_000_000 / 2**20,
    }


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _current_rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        pages = int(fh.read().split()[1])
    return pages * resource.getpagesize() / 2**20


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="wmrmoe bench train", description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="cpu")
    p.add_argument("--seconds", type=float, default=60.0, help="measurement time per figure")
    p.add_argument(
        "--mode",
        choices=("rounds", "pipelined", "interleaved", "both", "all", "learner"),
        default="both",
        help="sampling mode(s) to measure: both = rounds and pipelined (default), all = these and "
        "interleaved (see the module docstring); learner: no sampling, the learner and replay only",
    )
    p.add_argument(
        "--learner-threads",
        default="1",
        help="torch threads of the learner figure, e.g. 1,2 to compare (two alternating rounds; "
        "default 1, wmrmoe train's default)",
    )
    p.add_argument(
        "--rounds",
        type=int,
        default=3,
        help="interleaved mode: rounds of a 1-runner and a 2-runner phase, --seconds/ROUNDS each (default 3)",
    )
    p.add_argument(
        "--envs-per-runner",
        type=int,
        default=1,
        help="also measure one runner with this many envs against one with a single env (default 1: off)",
    )
    p.add_argument(
        "--device",
        choices=("cpu", "cuda"),
        default="cpu",
        help="device of the learner figure (default cpu; cuda puts the local learner on one GPU)",
    )
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.seconds <= 0:
        p.error(f"--seconds {args.seconds}: give a positive measurement time, e.g. 60")
    if not 1 <= args.rounds <= 100:
        p.error(f"--rounds {args.rounds}: give 1 to 100 rounds")
    if not 1 <= args.envs_per_runner <= 64:
        p.error(f"--envs-per-runner {args.envs_per_runner}: give 1 (off) to 64 envs per runner")
    try:
        threads = [int(t) for t in args.learner_threads.split(",")]
    except ValueError:
        threads = []
    if not threads or any(not 1 <= t <= 64 for t in threads) or len(set(threads)) < len(threads):
        p.error(f"--learner-threads {args.learner_threads!r}: give distinct counts 1-64, e.g. 1 or 1,2")
    if args.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            p.error("--device cuda but no CUDA device is visible; use --device cpu")
    if args.mode == "learner" and args.envs_per_runner > 1:
        p.error("--envs-per-runner measures sampling; --mode learner measures none")
    modes = {
        "both": ("rounds", "pipelined"),
        "all": ("rounds", "pipelined", "interleaved"),
        "learner": (),
    }.get(args.mode, (args.mode,))
    from wmrmoe_ray.core.config import MethodConfig
    from wmrmoe_ray.core.strict_config import ConfigError

    try:
        MethodConfig.from_preset(args.preset)  # before Ray starts
    except ConfigError as exc:
        p.error(str(exc))
    import torch

    from wmrmoe_ray.cluster import init_ray

    torch.set_num_threads(1)
    replay = replay_memory()  # first: its RSS figure needs a heap without freed memory to reuse
    ray = init_ray(None, num_cpus=3)
    try:
        sampled = {}
        for mode in modes:
            if mode == "interleaved":
                sampled[mode] = interleaved(args.preset, args.seconds, args.rounds)
                continue
            one = sampling(args.preset, 1, args.seconds, mode)
            two = sampling(args.preset, 2, args.seconds, mode)
            sampled[mode] = {
                "sampling_1_runner": one,
                "sampling_2_runners": two,
                "speedup_2_over_1": two["steps_per_s"] / one["steps_per_s"],
            }
        vector = None
        if args.envs_per_runner > 1:
            single = sampled.get("rounds", {}).get("sampling_1_runner")
            if single is None:  # --mode pipelined: the single-env reference in rounds mode
                single = sampling(args.preset, 1, args.seconds)
            many = sampling(args.preset, 1, args.seconds, envs=args.envs_per_runner)
            vector = {
                "sampling_1_env": single,
                "sampling_e_envs": many,
                "speedup_e_over_1": many["steps_per_s"] / single["steps_per_s"],
            }
        by_threads: dict[int, list[float]] = {t: [] for t in threads}
        learn: dict[str, Any] = {}
        for _ in range(2 if len(threads) > 1 else 1):  # alternating: the machine's drift hits all
            for t in threads:
                figure = learner(args.preset, args.seconds, threads=t, device=args.device)
                by_threads[t].append(figure["updates_per_s"])
                if t == threads[0] and not learn:
                    learn = figure
    finally:
        ray.shutdown()
    if len(threads) > 1:
        learn["updates_per_s_by_threads"] = {str(t): v for t, v in by_threads.items()}
    out = {"preset": args.preset, "sampling": sampled, "learner": learn, "replay": replay}
    if vector is not None:
        out["envs_per_runner"] = vector
    runner_rss = max(
        (
            m[k]["runner_peak_rss_mb"]
            for m in sampled.values()
            for k in ("sampling_1_runner", "sampling_2_runners")
        ),
        default=float("nan"),
    )
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for mode, m in sampled.items():
            one, two = m["sampling_1_runner"], m["sampling_2_runners"]
            print(
                f"sampling ({mode}): 1 runner {one['steps_per_s']:.1f} steps/s, 2 runners "
                f"{two['steps_per_s']:.1f} steps/s, ratio {m['speedup_2_over_1']:.2f}; planner share "
                f"{one['planner_share']:.2f} / {two['planner_share']:.2f}; runners busy "
                f"{one['runner_busy_fraction']:.2f} / {two['runner_busy_fraction']:.2f}"
            )
            if "rounds" in m:
                ratios = ", ".join(f"{r['ratio']:.2f}" for r in m["rounds"])
                print(f"  interleaved rounds' ratios: {ratios}")
        if vector is not None:
            one, many = vector["sampling_1_env"], vector["sampling_e_envs"]
            print(
                f"envs per runner (rounds, 1 runner): 1 env {one['steps_per_s']:.1f} steps/s, "
                f"{many['envs_per_runner']} envs {many['steps_per_s']:.1f} steps/s, ratio "
                f"{vector['speedup_e_over_1']:.2f}; planner share {one['planner_share']:.2f} / "
                f"{many['planner_share']:.2f}; runner peak RSS {many['runner_peak_rss_mb']:.0f} MB"
            )
        runner = f", runner {runner_rss:.0f} MB" if sampled else ""
        print(
            f"learner ({learn['threads']} thread(s)): {learn['updates_per_s']:.2f} updates/s of "
            f"{learn['replayed_steps_per_update']} replayed steps; peak RSS learner "
            f"{learn['learner_peak_rss_mb']:.0f} MB{runner}"
        )
        if len(threads) > 1:
            for t, rates in by_threads.items():
                print(f"  learner on {t} thread(s): {', '.join(f'{r:.2f}' for r in rates)} updates/s")
        r = out["replay"]
        print(
            f"replay: {r['bytes_per_step']:.0f} B/step (RSS {r['rss_bytes_per_step']:.0f} B/step at "
            f"{r['steps']} steps) -> {r['implied_1m_steps_mib']:.0f} MiB for 1 000 000 steps"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
