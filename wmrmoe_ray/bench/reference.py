"""``wmrmoe bench reference``: a baseline's learner on a standard task, so that a weak highway result
is not a broken implementation.

Trains ``--algo`` (``sac``, ``sac-lag``) with the same RLlib configuration that ``wmrmoe train --algo`` uses
(:func:`wmrmoe_ray.baselines.sac.sac_config`; the ``paper`` preset by default: one update per env
step, as SAC's paper and its usual Pendulum budget have it) on a
gymnasium task (default ``Pendulum-v1``: SAC's usual check, solved near -150 to -200, a random
policy near -1 200; a task without ``info["cost"]`` gives SAC-Lag zero costs, so its multiplier
stays at 0 and the check is of its SAC part and its plumbing), then evaluates the final policy
deterministically on ``--eval-episodes`` fresh episodes, as ``wmrmoe eval`` does (the squashed
Gaussian's mode). Prints one line per iteration and the verdict against ``--target``; writes the
curve and the verdict to ``--out`` (JSON) as it goes. Exit code 0 when the evaluated mean return
reaches the target, 1 when not.

Example::

    wmrmoe bench reference --algo sac --out runs/bench-reference/sac-pendulum.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np


def _write(out: Path, record: dict[str, Any]) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(out.suffix + ".tmp")
    tmp.write_text(json.dumps(record, indent=2))
    os.replace(tmp, out)


def evaluate(policy_act: Any, env_id: str, episodes: int, seed: int) -> list[float]:
    """Deterministic returns of ``policy_act(obs (1, D)) -> (1, A)`` on ``episodes`` seeded episodes."""
    import gymnasium as gym

    env = gym.make(env_id)
    returns = []
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        total, done = 0.0, False
        while not done:
            a = policy_act(np.asarray(obs, dtype=np.float32)[None])[0]
            low, high = env.action_space.low, env.action_space.high
            obs, r, terminated, truncated, _ = env.step(low + (a + 1.0) * 0.5 * (high - low))
            total += float(r)
            done = terminated or truncated
        returns.append(total)
    env.close()
    return returns


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="wmrmoe bench reference", description=__doc__.split("\n\n")[0])
    p.add_argument("--algo", choices=("sac", "sac-lag"), default="sac")
    p.add_argument("--env", default="Pendulum-v1", help="gymnasium task (default: %(default)s)")
    p.add_argument("--steps", type=int, default=20_000, help="env steps to train (default: %(default)s)")
    p.add_argument("--preset", default="paper", help="the baseline's preset (default: %(default)s)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="baseline override, e.g. --set sac.updates_per_step=1 (repeatable)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--target", type=float, default=-300.0, help="mean evaluated return to reach")
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--out", type=Path, default=None, help="JSON record (curve and verdict)")
    args = p.parse_args(argv)
    if args.steps < 1 or args.eval_episodes < 1:
        p.error("--steps and --eval-episodes: give at least 1")

    from wmrmoe_ray.baselines.config import baseline_config
    from wmrmoe_ray.cli.common import parse_assignments
    from wmrmoe_ray.core.strict_config import ConfigError, deep_merge

    overrides = deep_merge(parse_assignments(args.set, "--set"), {"training": {"seed": args.seed}})
    try:
        cfg = baseline_config(args.algo, args.preset, overrides)
    except ConfigError as exc:
        p.error(str(exc))

    import ray
    import torch

    from wmrmoe_ray.baselines.policy import BaselineBatchPolicy
    from wmrmoe_ray.baselines.sac import BaselineSACConfig, sac_config
    from wmrmoe_ray.baselines.sac_lag import BaselineSACLagConfig, sac_lag_config

    torch.set_num_threads(1)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    record: dict[str, Any] = {
        "algo": args.algo,
        "env": args.env,
        "config": cfg.to_dict(),
        "steps": args.steps,
        "target": args.target,
        "curve": [],
    }
    t0 = time.perf_counter()
    algo = None
    try:
        config_class, apply = {
            "sac": (BaselineSACConfig, sac_config),
            "sac-lag": (BaselineSACLagConfig, sac_lag_config),
        }[args.algo]
        config = config_class().environment(args.env).env_runners(num_env_runners=0)
        algo = apply(cfg, config).build_algo()
        while algo._env_steps < args.steps:
            result = algo.train()
            ret = float(result.get("env_runners", {}).get("episode_return_mean", np.nan))
            point = {
                "env_steps": algo._env_steps,
                "updates": float(result["wmrmoe/learner_updates"]),
                "return_mean": ret,
                "wall_s": time.perf_counter() - t0,
            }
            record["curve"].append(point)
            print(
                f"{point['env_steps']:>7d} env steps | {point['updates']:>7.0f} updates | "
                f"training return (episodes finished this iteration) {ret:8.1f} | {point['wall_s']:6.0f} s",
                file=sys.stderr,
                flush=True,
            )
            if args.out:
                _write(args.out, record)
        ckpt = Path(os.environ.get("TMPDIR", "/tmp")) / f"wmrmoe-reference-{os.getpid()}"
        algo.save_to_path(str(ckpt))
        policy = BaselineBatchPolicy(str(ckpt), None, {})  # type: ignore[arg-type]
        returns = evaluate(lambda o: policy.act(o, np.ones(1, bool)), args.env, args.eval_episodes, 10_000)
    finally:
        if algo is not None:
            algo.stop()
        ray.shutdown()
    mean = float(np.mean(returns))
    se = float(np.std(returns, ddof=1) / np.sqrt(len(returns))) if len(returns) > 1 else 0.0
    passed = mean >= args.target
    record.update(
        {
            "eval_returns": returns,
            "eval_mean": mean,
            "eval_se": se,
            "passed": passed,
            "wall_s": time.perf_counter() - t0,
        }
    )
    if args.out:
        _write(args.out, record)
    print(
        f"{args.algo} on {args.env}: {args.steps} env steps, deterministic return {mean:.1f} +- {se:.1f} "
        f"(SE, {len(returns)} episodes) against the target {args.target:g}: "
        f"{'PASSED' if passed else 'NOT REACHED'} ({record['wall_s']:.0f} s)"
    )
    return 0 if passed else 1


if __name__ == "__main__":
    sys.exit(main())
