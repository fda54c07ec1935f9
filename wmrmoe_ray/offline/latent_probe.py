"""Where does the world model lose the observation? Probes of a trained RSSM's latent.

``python -m wmrmoe_ray.offline.latent_probe --model RUN/world_model.pt --data DATA_DIR [--out F]``

A trained world model (a ``wmrmoe wm-check`` run's ``world_model.pt``) filters the posterior along
the episodes of ``DATA_DIR/train.parquet``; then a fresh MLP decoder (the world model's decoder
shape: 2 hidden layers of 64, LayerNorm, SiLU; Adam 1e-3, batches of 1 024, ``--steps`` updates)
learns to reconstruct the observation from one part of the latent at a time, trained on the first
80 % of the rows and judged on the last 20 %:

- ``h``: the deterministic GRU state alone;
- ``z sample``: the posterior's one-hot sample alone; ``z probabilities``: its class probabilities;
- ``h + z probabilities``: everything the posterior knows;
- ``encoder embedding``: the encoder's output, before the posterior;
- ``observation``: the observation itself (what this probe reaches with all the information).

Each row gives the mean absolute error, in physical units, of the ego's lateral position and of
the nearest neighbour slot's longitudinal gap (where it holds a vehicle), and the model's own
decoder on the same rows. A part that the fresh decoder cannot read the gap from does not hold
it: no head reading that part (the cost head included) can know it either.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

PARTS = ("h", "z sample", "z probabilities", "h + z probabilities", "encoder embedding", "observation")


def latent_parts(wm: Any, episodes: list[dict[str, np.ndarray]]) -> tuple[dict[str, Any], Any]:
    """The posterior's parts along every episode, concatenated: ``({part: (n, F)}, obs (n, D))``;
    ``"own"`` is the model's own decoder on its posterior sample."""
    import torch

    from wmrmoe_ray.core.networks import symlog

    cols: dict[str, list[Any]] = {p: [] for p in (*PARTS, "own")}
    obs_all = []
    with torch.no_grad():
        for ep in episodes:
            obs = torch.as_tensor(ep["obs"])
            posts, _ = wm.observe(
                obs[None], torch.as_tensor(ep["prev_action"])[None], torch.as_tensor(ep["is_first"])[None]
            )
            probs = posts["logits"][0].exp().flatten(1)
            cols["h"].append(posts["deter"][0])
            cols["z sample"].append(posts["stoch"][0].flatten(1))
            cols["z probabilities"].append(probs)
            cols["h + z probabilities"].append(torch.cat([posts["deter"][0], probs], 1))
            cols["encoder embedding"].append(wm.encoder(wm.obs_target(obs)))
            cols["observation"].append(symlog(obs))
            cols["own"].append(wm.decode(wm.features({k: v[0] for k, v in posts.items()})))
            obs_all.append(obs)
    return {p: torch.cat(v) for p, v in cols.items()}, torch.cat(obs_all)


def errors(rec: Any, obs: Any) -> dict[str, float]:
    """Mean absolute error of ego y [m] and of the nearest neighbour's dx [m] (present slots)."""
    from wmrmoe_ray.core.layout import DEFAULT_LAYOUT, present

    _, scale = DEFAULT_LAYOUT.offsets_scales()
    held = present(obs[:, 10], obs[:, 11])
    dx = ((rec[:, 6] - obs[:, 6]).abs()[held] * float(scale[6])).mean()
    y = ((rec[:, 1] - obs[:, 1]).abs() * float(scale[1])).mean()
    return {"ego_y_m": float(y), "nb0_dx_m": float(dx)}


def probe(inputs: Any, obs: Any, steps: int, seed: int) -> dict[str, float]:
    """Train a fresh decoder ``inputs -> symlog(obs)`` on the first 80 % of rows, judge the rest."""
    import torch

    from wmrmoe_ray.core.networks import MLP, symexp, symlog

    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    n = len(obs)
    cut = int(0.8 * n)
    net = MLP(inputs.shape[1], obs.shape[1], 64, 2)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    target = symlog(obs)
    for _ in range(steps):
        idx = torch.randint(0, cut, (1024,), generator=g)
        loss = (net(inputs[idx]) - target[idx]).pow(2).sum(-1).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    with torch.no_grad():
        rec = symexp(net(inputs[cut:])).clamp(-1.0, 1.0)
    return errors(rec, obs[cut:])


def run(model: str, data: str, episodes: int, steps: int, seed: int) -> dict[str, Any]:
    import torch

    from wmrmoe_ray.core.strict_config import from_mapping
    from wmrmoe_ray.core.world_model import RSSMWorldModel, WorldModelConfig
    from wmrmoe_ray.offline.wm_check import episodes_from_table

    ckpt = torch.load(model, map_location="cpu", weights_only=True)
    wm = RSSMWorldModel(from_mapping(WorldModelConfig, ckpt["config"]))
    wm.load_state_dict(ckpt["state_dict"])
    wm.eval()
    eps = episodes_from_table(Path(data) / "train.parquet")[:episodes]
    parts, obs = latent_parts(wm, eps)
    cut = int(0.8 * len(obs))
    rows = {"own decoder (posterior sample)": errors(parts["own"][cut:], obs[cut:])}
    for p in PARTS:
        rows[p] = probe(parts[p], obs, steps, seed)
    return {"model": model, "data": data, "episodes": len(eps), "rows_judged": len(obs) - cut, "probes": rows}


def markdown(res: dict[str, Any]) -> str:
    lines = [
        f"Latent probe of {res['model']} on {res['episodes']} episodes of {res['data']} "
        f"({res['rows_judged']} rows judged):",
        "",
        "| decoder input | ego y error (m) | nearest neighbour dx error (m) |",
        "|---|---|---|",
    ]
    lines += [f"| {k} | {v['ego_y_m']:.2f} | {v['nb0_dx_m']:.2f} |" for k, v in res["probes"].items()]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m wmrmoe_ray.offline.latent_probe", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--model", required=True, help="world_model.pt of a `wmrmoe wm-check` run")
    ap.add_argument("--data", required=True, help="directory with train.parquet (a wm-check --out or --data)")
    ap.add_argument("--episodes", type=int, default=150, help="episodes of train.parquet to use (150)")
    ap.add_argument("--steps", type=int, default=2500, help="updates of each fresh decoder (2500)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", help="write the result as JSON here")
    args = ap.parse_args(argv)
    for path, what in ((Path(args.model), "--model"), (Path(args.data) / "train.parquet", "--data")):
        if not path.is_file():
            print(
                f"error: {what}: {path} does not exist; give a `wmrmoe wm-check` run's files.",
                file=sys.stderr,
            )
            return 2
    if args.episodes < 1 or args.steps < 1:
        print("error: --episodes and --steps must be at least 1.", file=sys.stderr)
        return 2
    import torch

    torch.set_num_threads(1)
    res = run(args.model, args.data, args.episodes, args.steps, args.seed)
    print(markdown(res))
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
