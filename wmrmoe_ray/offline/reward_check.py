"""Does a checkpoint's world model price speed as the env does? Open-loop reward by ego speed.

``python -m wmrmoe_ray.offline.reward_check --policy RUN_OR_CHECKPOINT --data HELDOUT.parquet
[--horizon 15] [--stride 3] [--samples 8]``

``--data`` is a ``heldout.parquet`` written by ``wmrmoe wm-check`` (rows ``episode, t, obs,
prev_action, action, reward, is_first``). For every ``stride``-th start point of every episode the
posterior is filtered over ``o_0..o_t``, then ``horizon`` steps are imagined under the real actions
(``samples`` latent samples, truncated by the predicted continuation); the predicted reward sum is
compared with the realised one, grouped by the ego's speed at the start point. No Ray.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

SPEED_BINS = ((0.0, 20.0), (20.0, 25.0), (25.0, 28.0), (28.0, 30.0), (30.0, 32.0), (32.0, 60.0))


def reward_by_speed(
    policy: str, data: str, horizon: int = 15, stride: int = 3, samples: int = 8, seed: int = 0
) -> list[dict[str, Any]]:
    """One row per speed bin: start points, mean predicted and realised ``horizon``-step reward.

    The filtering and the open-loop imagination are ``wm-check``'s (``wm.observe``,
    ``wm.rollout``, :func:`~wmrmoe_ray.core.returns.discounted_sum` with ``gamma = 1``)."""
    from wmrmoe_ray.core.layout import DEFAULT_LAYOUT, EGO_FEATURES
    from wmrmoe_ray.core.protocols import expand_state
    from wmrmoe_ray.core.returns import discounted_sum
    from wmrmoe_ray.eval.checkpoint_policy import build_agent, resolve_checkpoint_dir
    from wmrmoe_ray.offline.wm_check import episodes_from_table
    from wmrmoe_ray.rllib.policy_file import load_policy_payload

    agent, _, _ = build_agent(load_policy_payload(resolve_checkpoint_dir(policy)))
    wm = agent.parts.world_model
    vx = EGO_FEATURES.index("vx")
    off, scale = (float(a[vx]) for a in DEFAULT_LAYOUT.offsets_scales())
    gen = torch.Generator().manual_seed(seed)
    points: list[np.ndarray] = []
    with torch.no_grad():
        for ep in episodes_from_table(data):
            ts = torch.arange(0, max(len(ep["obs"]) - horizon - 1, 0), stride)
            if len(ts) == 0:
                continue
            posts, _ = wm.observe(
                torch.as_tensor(ep["obs"])[None],
                torch.as_tensor(ep["prev_action"])[None],
                torch.as_tensor(ep["is_first"])[None],
                generator=gen,
            )
            state = expand_state({k: v[0, ts] for k, v in posts.items()}, samples)
            windows = torch.as_tensor(ep["action"])[ts[:, None] + torch.arange(horizon)]  # (n, H, A)
            roll = wm.rollout(state, windows.repeat_interleave(samples, dim=0), generator=gen)
            pred = wm.predict(wm.features(roll))
            predicted = discounted_sum(pred.reward, pred.cont, 1.0).reshape(len(ts), samples).mean(1)
            reward = np.asarray(ep["reward"], dtype=np.float64)
            realised = [reward[t + 1 : t + 1 + horizon].sum() for t in ts.tolist()]
            speed = ep["obs"][ts.numpy(), vx] * scale + off
            points.append(np.stack([speed, predicted.numpy(), realised], 1))
    a = np.concatenate(points).astype(np.float64) if points else np.zeros((0, 3))
    out = []
    for lo, hi in SPEED_BINS:
        m = (a[:, 0] >= lo) & (a[:, 0] < hi)
        if m.any():
            out.append(
                {
                    "speed": [lo, hi],
                    "n": int(m.sum()),
                    "predicted": float(a[m, 1].mean()),
                    "realised": float(a[m, 2].mean()),
                }
            )
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m wmrmoe_ray.offline.reward_check", description=__doc__)
    p.add_argument("--policy", required=True, help="run or checkpoint directory")
    p.add_argument("--data", required=True, help="heldout.parquet of `wmrmoe wm-check`")
    p.add_argument("--horizon", type=int, default=15)
    p.add_argument("--stride", type=int, default=3)
    p.add_argument("--samples", type=int, default=8)
    a = p.parse_args(argv)
    if a.horizon < 1 or a.stride < 1 or a.samples < 1:
        p.error("--horizon, --stride and --samples take 1 or more")
    torch.set_num_threads(1)
    try:
        rows = reward_by_speed(a.policy, a.data, a.horizon, a.stride, a.samples)
    except (OSError, ValueError, KeyError) as exc:
        p.error(f"{type(exc).__name__}: {exc}")
    print(f"| ego speed (m/s) | start points | predicted {a.horizon}-step reward | realised |")
    print("|---|---|---|---|")
    for r in rows:
        lo, hi = r["speed"]
        print(f"| {lo:g}-{hi:g} | {r['n']} | {r['predicted']:.2f} | {r['realised']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
