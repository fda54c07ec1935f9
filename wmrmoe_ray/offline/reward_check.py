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
    """One row per speed bin: start points, mean predicted and realised ``horizon``-step reward."""
    import pyarrow.parquet as pq

    from wmrmoe_ray.core.layout import DEFAULT_LAYOUT, EGO_FEATURES
    from wmrmoe_ray.eval.checkpoint_policy import build_agent, resolve_checkpoint_dir
    from wmrmoe_ray.rllib.policy_file import load_policy_payload

    agent, _, _ = build_agent(load_policy_payload(resolve_checkpoint_dir(policy)))
    wm = agent.parts.world_model
    vx = EGO_FEATURES.index("vx")
    off, scale = (float(a[vx]) for a in DEFAULT_LAYOUT.offsets_scales())
    gen = torch.Generator().manual_seed(seed)
    table = pq.read_table(data).to_pandas()
    points: list[tuple[float, float, float]] = []
    with torch.no_grad():
        for _, ep in table.groupby("episode"):
            ep = ep.sort_values("t")
            obs = torch.tensor(np.stack(ep["obs"].to_numpy()), dtype=torch.float32)
            act = torch.tensor(np.stack(ep["action"].to_numpy()), dtype=torch.float32)
            prev = torch.tensor(np.stack(ep["prev_action"].to_numpy()), dtype=torch.float32)
            first = torch.tensor(ep["is_first"].to_numpy().astype(bool))
            reward = ep["reward"].to_numpy(dtype=np.float64)
            state, posts = wm.initial_state(1), []
            for i in range(len(ep)):
                state, _ = wm.obs_step(
                    state, prev[i : i + 1], obs[i : i + 1], first[i : i + 1], generator=gen
                )
                posts.append(state)
            for i in range(0, len(ep) - horizon - 1, stride):
                s = {k: v.repeat(samples, *[1] * (v.dim() - 1)) for k, v in posts[i].items()}
                pred, alive = torch.zeros(samples), torch.ones(samples)
                for k in range(horizon):
                    s = wm.img_step(s, act[i + k].expand(samples, -1), gen)
                    p = wm.predict(wm.features(s))
                    pred, alive = pred + alive * p.reward, alive * p.cont
                speed = float(obs[i, vx]) * scale + off
                points.append((speed, float(pred.mean()), float(reward[i + 1 : i + 1 + horizon].sum())))
    a = np.asarray(points, dtype=np.float64).reshape(-1, 3)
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
