"""World-model offline check: open-loop prediction quality on held-out episodes.

``wmrmoe wm-check --out DIR [--steps 25000] [--train-updates 3000] [--seed 0]``

1. collects training and held-out episodes (disjoint seeds) with the rule expert plus exploration
   noise (:mod:`wmrmoe_ray.offline.collect`), or reads them from ``--data DIR``;
2. trains the RSSM (:mod:`wmrmoe_ray.core.world_model`) on the training episodes;
3. for every start point ``t`` of every held-out episode: the posterior is filtered over
   ``o_0..o_t``, then ``H`` steps are imagined under the *real* actions ``a_t..a_{t+H-1}``; the
   predicted ``H``-step discounted cost is ``mean_samples sum_k gamma_c^k (prod_{j<k} cont_j) c_k``
   (wmrmoe_ray.core.returns.discounted_sum, truncated by the predicted continuation);
4. the real figure is ``sum_k gamma_c^k c_{t+1+k}`` up to the episode's end; start points whose
   window runs into the time limit (truncation, not termination) are left out;
5. reports the Spearman rank correlation between predicted and real discounted cost and the AUROC
   of "a collision within H steps" scored by the predicted discounted cost, for the world model
   and for a constant-velocity kinematic reference (every observed vehicle and the ego extrapolated
   at constant velocity from ``o_t``; cost = the env's own DRF on the extrapolated scene plus
   ``c_col`` on box overlap, ``c_out`` beyond a road edge, truncated at the first such event).

Targets: Spearman >= 0.7, AUROC >= 0.9, after training on >= 20 000 steps.
``gamma_c = 0.97`` by default: over H = 15 the last step still weighs 0.65, so late events count.
Writes ``results.json``, ``results.md``, ``world_model.pt`` (and the collected Parquet files) in ``--out``.

**Checkpoint mode**: ``wmrmoe wm-check --policy RUN_OR_CHECKPOINT --out DIR [--episodes 50]
[--min-collisions 20] [--max-episodes 500] [--density medium] [--behaviour explore] [--noise 0.3]
[--collision-window 10] [--seed-bank 0]`` judges the world model of a ``wmrmoe train`` checkpoint
(``wmrmoe_policy.pt``, read with ``weights_only=True``; nothing is trained or written outside
``--out``). Held-out episodes run on evaluation seeds (wmrmoe_ray/eval/seeds.py, disjoint from every
training seed) in the checkpoint's own env config at ``--density``, under a noisy behaviour policy:
``explore`` (the checkpoint's prefill policy: rule expert, aggressive episodes, bursts, plus
Gaussian noise ``--noise``), ``collect`` (this module's rule expert plus OU noise of std ``--noise``
and bursts) or ``plan`` (the checkpoint's planner plus Gaussian noise). Episodes are added, in seed
order, until there are at least ``--episodes`` of them and ``--min-collisions`` collisions, or
``--max-episodes``. ``H`` and ``gamma_c`` default to the checkpoint's planner. Figures, for the
world model and the constant-velocity reference: the AUROC of the predicted H-step cost for "a
collision within ``--collision-window`` steps"; over those pre-collision start points the mean
predicted and realised H-step cost and their ratio; the Spearman figure as above. Targets:
AUROC >= 0.95, ratio >= 0.5. Writes ``results.json``, ``results.md``, ``heldout.parquet``.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from wmrmoe_ray.cli.common import UsageError, add_assignments, parse_assignments
from wmrmoe_ray.core.layout import FEATURES_PER_VEHICLE, Layout, present

TARGETS = {"spearman": 0.7, "auroc": 0.9}
MIN_TRAIN_STEPS = 20_000
RESULT_FILES = ("results.json", "results.md", "world_model.pt")
DEFAULT_HORIZON, DEFAULT_GAMMA_C = 15, 0.97  # without --policy (with it: the checkpoint's planner)
# checkpoint mode (--policy): a world model that sees collisions coming ranks the steps before
# them high and does not under-predict their cost by more than half
POLICY_TARGETS = {"auroc": 0.95, "pre_collision_ratio": 0.5}
POLICY_RESULT_FILES = ("results.json", "results.md", "heldout.parquet")
BEHAVIOURS = ("explore", "collect", "plan")
TRAINING_ONLY = (
    "steps",
    "eval_steps",
    "train_updates",
    "time_budget",
    "data",
    "heldout",
    "model",
    "method_set",
)
POLICY_ONLY = (
    "episodes",
    "max_episodes",
    "min_collisions",
    "density",
    "behaviour",
    "noise",
    "collision_window",
    "seed_bank",
)


# -- arguments ----------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="wmrmoe wm-check", description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--steps", type=int, default=60_000, help="training transitions to collect (%(default)s)")
    p.add_argument("--eval-steps", type=int, default=20_000, help="held-out transitions (%(default)s)")
    p.add_argument("--data", default=None, help="directory with train.parquet and heldout.parquet to reuse")
    p.add_argument(
        "--heldout",
        default=None,
        help="held-out episodes to judge on instead of --data's heldout.parquet: any heldout.parquet of "
        "wm-check, e.g. a checkpoint's planner episodes from --policy ... --behaviour plan",
    )
    p.add_argument("--train-updates", type=int, default=3_000, help="world-model updates (%(default)s)")
    p.add_argument(
        "--time-budget",
        type=float,
        default=None,
        help="stop training after this many seconds (default: none)",
    )
    p.add_argument("--seed", type=int, default=0, help="collection and training seed 0..999 (%(default)s)")
    p.add_argument("--workers", type=int, default=1, help="collection processes (%(default)s)")
    p.add_argument("--threads", type=int, default=1, help="torch threads for training (%(default)s)")
    p.add_argument(
        "--horizon",
        type=int,
        default=None,
        help=f"open-loop horizon H ({DEFAULT_HORIZON}; with --policy: the checkpoint's planner horizon)",
    )
    p.add_argument(
        "--gamma-c",
        type=float,
        default=None,
        help=f"cost discount gamma_c ({DEFAULT_GAMMA_C}; with --policy: the checkpoint planner's)",
    )
    p.add_argument("--samples", type=int, default=8, help="latent samples per start point (%(default)s)")
    p.add_argument("--eval-stride", type=int, default=1, help="use every k-th start point (%(default)s)")
    p.add_argument(
        "--bootstrap",
        type=int,
        default=200,
        help="episode resamples for 95 %% intervals, 0: none (%(default)s)",
    )
    p.add_argument(
        "--model",
        default=None,
        help="world_model.pt of an earlier run, or a `wmrmoe train` run directory or checkpoint (its world "
        "model): evaluate it, no training (needs --data or --heldout)",
    )
    add_assignments(
        p,
        "--method-set",
        dest="method_set",
        help="world-model config override, a key of the method's world_model section without the "
        "prefix (e.g. --method-set deter=64; repeatable)",
        what="world-model config overrides KEY=VALUE",
    )
    p.add_argument(
        "--collect-set",
        action="append",
        metavar="KEY=VALUE",
        help="CollectConfig override (env.X=... for env)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace results already in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    c = p.add_argument_group("checkpoint mode: judge a trained checkpoint's world model (no training)")
    c.add_argument("--policy", default=None, help="a `wmrmoe train` run directory or checkpoint")
    c.add_argument("--episodes", type=int, default=50, help="held-out episodes at least (%(default)s)")
    c.add_argument(
        "--min-collisions",
        type=int,
        default=20,
        help="add episodes until this many end in a collision (%(default)s)",
    )
    c.add_argument("--max-episodes", type=int, default=500, help="cap on held-out episodes (%(default)s)")
    c.add_argument("--density", default="medium", help="traffic density (%(default)s)")
    c.add_argument(
        "--behaviour",
        choices=BEHAVIOURS,
        default="explore",
        help="noisy behaviour policy (module docstring; %(default)s)",
    )
    c.add_argument("--noise", type=float, default=0.3, help="behaviour noise std (%(default)s)")
    c.add_argument(
        "--collision-window",
        type=int,
        default=10,
        help="label: a collision within this many steps (%(default)s)",
    )
    c.add_argument("--seed-bank", type=int, default=0, help="evaluation seed bank (%(default)s)")
    return p


def _explicit(args: argparse.Namespace, names: tuple[str, ...]) -> list[str]:
    """The options among ``names`` given a value other than their default."""
    defaults = build_parser()
    return ["--" + n.replace("_", "-") for n in names if getattr(args, n) != defaults.get_default(n)]


def prepare(args: argparse.Namespace) -> dict[str, Any]:
    """Validate everything before any work; returns the resolved configs."""
    from wmrmoe_ray.core.strict_config import from_mapping
    from wmrmoe_ray.core.world_model import WorldModelConfig
    from wmrmoe_ray.offline.collect import MAX_SEED, CollectConfig

    if args.policy is not None:
        return prepare_policy(args)
    stray = _explicit(args, POLICY_ONLY)
    if stray:
        raise UsageError(f"{', '.join(stray)} only apply with --policy (checkpoint mode).")
    args.horizon = DEFAULT_HORIZON if args.horizon is None else args.horizon
    args.gamma_c = DEFAULT_GAMMA_C if args.gamma_c is None else args.gamma_c
    checks = [
        (args.steps >= 1, f"--steps {args.steps}: give at least 1 (the acceptance run needs >= 20000)."),
        (args.eval_steps >= 1, f"--eval-steps {args.eval_steps}: give at least 1."),
        (args.train_updates >= 1, f"--train-updates {args.train_updates}: give at least 1."),
        (args.time_budget is None or args.time_budget > 0, "--time-budget must be > 0 seconds."),
        (0 <= args.seed <= MAX_SEED, f"--seed {args.seed}: use 0..{MAX_SEED}."),
        (args.workers >= 1, "--workers must be >= 1."),
        (args.threads >= 1, "--threads must be >= 1."),
        (1 <= args.horizon <= 100, f"--horizon {args.horizon}: use 1..100."),
        (0.0 < args.gamma_c <= 1.0, f"--gamma-c {args.gamma_c}: use a value in (0, 1]."),
        (args.samples >= 1, "--samples must be >= 1."),
        (args.eval_stride >= 1, "--eval-stride must be >= 1."),
        (args.bootstrap >= 0, "--bootstrap must be >= 0."),
        (
            args.model is None or args.data is not None or args.heldout is not None,
            "--model needs --data or --heldout (the episodes it is evaluated on).",
        ),
        (
            args.heldout is None or Path(args.heldout).is_file(),
            f"--heldout {args.heldout} is not a file; pass a heldout.parquet written by wm-check.",
        ),
        (args.model is None or not args.method_set, "--model brings its own config; drop --method-set."),
        (
            args.model is None or Path(args.model).exists(),
            f"--model {args.model} does not exist; pass a world_model.pt or a `wmrmoe train` run directory.",
        ),
    ]
    for ok, msg in checks:
        if not ok:
            raise UsageError(msg)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is a file; pass a directory.")
    existing = [f for f in RESULT_FILES if (out / f).exists()]
    if existing and not args.overwrite:
        raise UsageError(f"--out {out} already holds {', '.join(existing)}; pass --overwrite or another dir.")
    data = None
    if args.data is not None:
        data = Path(args.data)
        wanted = ("train.parquet",) if args.model is None else ()
        wanted += ("heldout.parquet",) if args.heldout is None else ()
        missing = [f for f in wanted if not (data / f).exists()]
        if missing:
            raise UsageError(f"--data {data} lacks {', '.join(missing)} (written by an earlier wm-check).")
    wm_cfg = from_mapping(WorldModelConfig, parse_assignments(args.method_set, "--method-set", "deter=64"))
    collect_cfg = from_mapping(
        CollectConfig, parse_assignments(args.collect_set, "--collect-set", "env.density=high")
    )
    model = None
    if args.model is not None:
        try:
            model = _load_model(args.model)
        except (ValueError, KeyError, RuntimeError) as exc:
            raise UsageError(f"--model {args.model}: {exc}") from None
        wm_cfg = model[0]
    return {"out": out, "data": data, "wm": wm_cfg, "collect": collect_cfg, "model": model}


# -- data -------------------------------------------------------------------------------------------
def episodes_from_table(path: Path) -> list[dict[str, np.ndarray]]:
    """Parquet rows -> per-episode arrays, in file order."""
    import pyarrow.parquet as pq

    table = pq.read_table(path).to_pydict()
    ep_ids = np.asarray(table["episode"])
    bounds = np.flatnonzero(np.diff(ep_ids)) + 1
    out = []
    for lo, hi in zip(np.r_[0, bounds], np.r_[bounds, len(ep_ids)], strict=True):
        out.append(
            {
                "obs": np.asarray(table["obs"][lo:hi], dtype=np.float32),
                "prev_action": np.asarray(table["prev_action"][lo:hi], dtype=np.float32),
                "action": np.asarray(table["action"][lo:hi], dtype=np.float32),
                "reward": np.asarray(table["reward"][lo:hi], dtype=np.float32),
                "cost": np.asarray(table["cost"][lo:hi], dtype=np.float32),
                "cont": np.asarray(table["cont"][lo:hi], dtype=np.float32),
                "is_first": np.asarray(table["is_first"][lo:hi], dtype=bool),
                "crashed": np.asarray(table["crashed"][lo:hi], dtype=bool),
                "offroad": np.asarray(table["offroad"][lo:hi], dtype=bool),
            }
        )
    return out


def clipped_closing(obs: np.ndarray) -> np.ndarray:
    """``(n,)`` bool: a vehicle ahead closes on the ego at the observation's clip or faster (its
    normalised relative speed at -1: the observation cannot tell 20 m/s from more)."""
    nb = obs[:, FEATURES_PER_VEHICLE:].reshape(len(obs), -1, FEATURES_PER_VEHICLE)
    ahead = present(nb[..., 4], nb[..., 5]) & (nb[..., 0] > 0)
    return (ahead & (nb[..., 2] <= -0.999)).any(-1)


def episode_stats(episodes: list[dict[str, np.ndarray]]) -> dict[str, Any]:
    if not episodes:
        return {"episodes": 0, "steps": 0, "collisions": 0, "road_departures": 0, "cost_ge_1_steps": 0}
    obs = np.concatenate([e["obs"] for e in episodes])
    pre = [e["obs"][max(0, len(e["obs"]) - 11) : -1] for e in episodes if e["crashed"][-1]]
    return {
        "episodes": len(episodes),
        "steps": int(sum(len(e["obs"]) - 1 for e in episodes)),
        "collisions": int(sum(e["crashed"][-1] for e in episodes)),
        "road_departures": int(sum(e["offroad"][-1] and not e["crashed"][-1] for e in episodes)),
        "cost_ge_1_steps": int(sum((e["cost"] >= 1).sum() for e in episodes)),
        "ego_speed_median_mps": float(np.median(Layout().to_physical(obs)[:, 2])),
        "clipped_closing_share": float(clipped_closing(obs).mean()),
        # the 10 observations before each collision
        "clipped_closing_share_pre_collision": (
            float(clipped_closing(np.concatenate(pre)).mean()) if pre else math.nan
        ),
    }


# -- training ---------------------------------------------------------------------------------------
def train_world_model(
    wm: Any,
    episodes: list[dict[str, np.ndarray]],
    updates: int,
    time_budget: float | None,
    seed: int,
    progress: bool,
) -> dict[str, Any]:
    """Adam on uniformly sampled ``(B, T)`` windows of the concatenated training episodes."""
    import torch

    from wmrmoe_ray.core.world_model import BATCH_KEYS

    cfg = wm.cfg
    stream = {k: torch.as_tensor(np.concatenate([e[k] for e in episodes])) for k in BATCH_KEYS}
    n = stream["obs"].shape[0]
    t_len = min(cfg.seq_len, n)
    g = torch.Generator().manual_seed(seed)
    offsets = torch.arange(t_len)

    def uniform_windows() -> dict[str, Any]:
        starts = torch.randint(0, n - t_len + 1, (cfg.batch_size,), generator=g)
        return {k: v[starts[:, None] + offsets] for k, v in stream.items()}

    fit = fit_world_model(wm, uniform_windows, updates, time_budget, progress, "train world model")
    return {**fit, "samples_seen": fit["updates"] * cfg.batch_size * t_len}


def fit_world_model(
    wm: Any,
    next_batch: Any,
    updates: int,
    time_budget: float | None,
    progress: bool,
    desc: str,
    after_update: Any = None,
) -> dict[str, Any]:
    """Adam at the model's learning rate on the ELBO of ``next_batch()``'s ``(B, T)`` batches, the
    gradient clipped; the metrics averaged every 50 updates; ``after_update(done)`` after each."""
    import torch
    from tqdm import tqdm

    cfg = wm.cfg
    opt = torch.optim.Adam(wm.parameters(), lr=cfg.lr, eps=cfg.eps)
    history: list[dict[str, float]] = []
    t0 = time.perf_counter()
    done = 0
    bar = tqdm(total=updates, desc=desc, disable=not progress)
    window: list[dict[str, float]] = []
    for step in range(updates):
        loss, metrics, _ = wm.loss(next_batch())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(wm.parameters(), cfg.grad_clip)
        opt.step()
        done = step + 1
        window.append({**metrics, "wm/grad_norm": float(grad_norm)})
        if done % 50 == 0 or done == updates:
            mean = {k: float(np.mean([m[k] for m in window])) for k in window[0]}
            history.append({"update": done, "elapsed_s": time.perf_counter() - t0, **mean})
            bar.set_postfix(loss=f"{mean['wm/loss']:.3f}", cost=f"{mean['wm/cost']:.3f}")
            window = []
        if after_update is not None:
            after_update(done)
        bar.update(1)
        if time_budget is not None and time.perf_counter() - t0 > time_budget:
            break
    bar.close()
    wall = time.perf_counter() - t0
    return {
        "updates": done,
        "wall_s": wall,
        "updates_per_s": done / wall if wall > 0 else math.nan,
        "history": history,
    }


# -- open-loop evaluation ---------------------------------------------------------------------------
def start_points(ep: dict[str, np.ndarray], horizon: int, stride: int) -> np.ndarray:
    """Start indices ``t`` whose window ``t+1..t+H`` ends inside the episode or at its termination."""
    steps = len(ep["obs"]) - 1
    terminated = ep["cont"][-1] == 0.0
    ts = np.arange(0, steps, stride)
    return ts[(ts + horizon <= steps) | terminated]


def real_targets(
    ep: dict[str, np.ndarray], ts: np.ndarray, horizon: int, gamma_c: float
) -> dict[str, np.ndarray]:
    steps = len(ep["obs"]) - 1
    disc = gamma_c ** np.arange(horizon)
    dc, col, event, lead = [], [], [], []
    for t in ts:
        hi = min(t + 1 + horizon, steps + 1)
        c = ep["cost"][t + 1 : hi]
        crashed = ep["crashed"][t + 1 : hi]
        dc.append(float((disc[: len(c)] * c).sum()))
        col.append(bool(crashed.any()))
        event.append(bool((crashed | ep["offroad"][t + 1 : hi]).any()))
        lead.append(int(np.argmax(crashed)) + 1 if crashed.any() else 0)
    return {
        "dc": np.asarray(dc),
        "collision": np.asarray(col),
        "event": np.asarray(event),
        "steps_to_collision": np.asarray(lead, dtype=np.int64),  # k of o_{t+k}, 0: none within H
    }


# lead-time buckets [steps] of the AUROC by steps to the collision (each against all negatives)
LEAD_BUCKETS = ((1, 2), (3, 5), (6, 10), (11, 15))


def auroc_by_lead(score: np.ndarray, lead: np.ndarray, horizon: int) -> dict[str, dict[str, float]]:
    """AUROC of ``score`` for "a collision k steps ahead" per bucket of k, against every start
    point with no collision within H: how far ahead a predictor sees the collisions it ranks."""
    neg = lead == 0
    out = {}
    for lo, hi in LEAD_BUCKETS:
        if lo > horizon:
            break
        pos = (lead >= lo) & (lead <= min(hi, horizon))
        m = neg | pos
        out[f"{lo}-{min(hi, horizon)}"] = {"positives": int(pos.sum()), "auroc": auroc(score[m], pos[m])}
    return out


def world_model_predictions(
    wm: Any, ep: dict[str, np.ndarray], ts: np.ndarray, horizon: int, gamma_c: float, samples: int, seed: int
) -> dict[str, np.ndarray]:
    """Posterior up to ``t``, then ``H`` imagined steps under the real actions, ``samples`` times;
    ``recon`` decodes the posterior at ``t``, ``decoded (n, H, D)`` the imagined states (sample mean)."""
    import torch

    from wmrmoe_ray.core.protocols import expand_state
    from wmrmoe_ray.core.returns import discounted_sum

    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        obs = torch.as_tensor(ep["obs"])[None]
        prev = torch.as_tensor(ep["prev_action"])[None]
        first = torch.as_tensor(ep["is_first"])[None]
        posts, _ = wm.observe(obs, prev, first, generator=g)
        tt = torch.as_tensor(ts)
        state = {k: v[0, tt] for k, v in posts.items()}
        recon = wm.decode(wm.features(state)).numpy()
        act = torch.as_tensor(ep["action"])
        pad = torch.cat([act, torch.zeros(horizon, act.shape[1])])
        windows = pad[tt[:, None] + torch.arange(horizon)]  # (n, H, A); zeros past the episode's end
        state = expand_state(state, samples)
        windows = windows.repeat_interleave(samples, dim=0)
        roll = wm.rollout(state, windows, generator=g)
        feat = wm.features(roll)
        pred = wm.predict(feat)
        dc = discounted_sum(pred.cost, pred.cont, gamma_c).reshape(len(ts), samples).mean(1)
        term = (1.0 - pred.cont.prod(-1)).reshape(len(ts), samples).mean(1)
        decoded = wm.decode(feat).reshape(len(ts), samples, horizon, -1).mean(1).numpy()
    return {
        "dc": dc.numpy().astype(np.float64),
        "termination": term.numpy().astype(np.float64),
        "recon": recon,
        "decoded": decoded,
    }


def crash_step_recognition(wm: Any, episodes: list[dict[str, np.ndarray]], seed: int) -> dict[str, Any]:
    """Does the cost head see a collision where one is? On every step of every episode: the cost
    predicted on the posterior (which has seen ``o_t``, the collision's observation at a collision
    step) and one prior step ahead (from the posterior at ``t - 1`` under the real action), at the
    collision steps against all others: their means, the realised cost at the collision steps,
    and the AUROC of the predicted cost for "this step is a collision"."""
    import torch

    g = torch.Generator().manual_seed(seed)
    pred: dict[str, list[np.ndarray]] = {"posterior": [], "prior_1": []}
    real, crash = [], []
    with torch.no_grad():
        for ep in episodes:
            prev = torch.as_tensor(ep["prev_action"])
            obs, first = torch.as_tensor(ep["obs"])[None], torch.as_tensor(ep["is_first"])[None]
            posts, _ = wm.observe(obs, prev[None], first, generator=g)
            post = {k: v[0] for k, v in posts.items()}
            pred["posterior"].append(wm.predict(wm.features(post)).cost.numpy())
            before = {k: v[:-1] for k, v in post.items()}
            one = wm.predict(wm.features(wm.img_step(before, prev[1:], g))).cost.numpy()
            pred["prior_1"].append(np.r_[np.nan, one])  # no prior step into an episode's first row
            real.append(ep["cost"])
            crash.append(ep["crashed"] & ~ep["is_first"])
    cost, is_crash = np.concatenate(real), np.concatenate(crash)
    out: dict[str, Any] = {"collision_steps": int(is_crash.sum()), "realised_cost_at_collisions": math.nan}
    if is_crash.any():
        out["realised_cost_at_collisions"] = float(cost[is_crash].mean())
    for name, values in pred.items():
        p = np.concatenate(values)
        ok = np.isfinite(p)
        out[name] = {
            "predicted_at_collisions": float(p[ok & is_crash].mean()) if (ok & is_crash).any() else math.nan,
            "predicted_elsewhere": float(p[ok & ~is_crash].mean()),
            "auroc": auroc(p[ok], is_crash[ok]),
        }
    return out


def crash_step_table(rec: dict[str, Any] | None) -> list[str]:
    """Markdown rows of :func:`crash_step_recognition`."""
    if not rec:
        return []
    lines = [
        f"Collision steps recognised ({rec['collision_steps']} collision steps; realised cost there "
        f"{rec['realised_cost_at_collisions']:.2f}): the cost predicted at the step itself",
        "",
        "| from | predicted at collision steps | predicted elsewhere | AUROC, step is a collision |",
        "|---|---|---|---|",
    ]
    for name, label in (("posterior", "posterior (has seen the step)"), ("prior_1", "prior, one step ahead")):
        m = rec[name]
        cells = (m["predicted_at_collisions"], m["predicted_elsewhere"], m["auroc"])
        lines.append(f"| {label} | " + " | ".join(f"{v:.3f}" for v in cells) + " |")
    return [*lines, ""]


# the decoded quantities judged against the observation, in physical units: name -> (column,
# velocity column for the constant-velocity reference or None); ``nb0`` is the nearest neighbour
DECODED = {"ego_y_m": (1, 3), "ego_vx_mps": (2, None), "nb0_dx_m": (6, 8), "nb0_dy_m": (7, 9)}
DECODE_STEPS = (0, 1, 5, 15)  # k = 0: the posterior decoded against the observation it came from


def decode_errors(
    obs: np.ndarray,
    ts: np.ndarray,
    recon: np.ndarray,
    decoded: np.ndarray,
    layout: Any = None,
    dt: float = 0.1,
    steps: tuple[int, ...] = DECODE_STEPS,
) -> dict[str, np.ndarray]:
    """Absolute errors ``err/<model|cv>/k<k>/<quantity>`` per start point (NaN where the step lies
    past the episode's end or, for a neighbour quantity, the real slot is empty).

    ``recon (n, D)`` decodes the posterior at ``t``; ``decoded (n, H, D)`` the imagined ``s_{t+k}``,
    ``k = 1..H``, averaged over latent samples. The constant-velocity reference extrapolates
    ``o_t``'s positions at their (relative) velocity over ``k`` steps of ``dt``; at ``k = 0`` it
    is exact. ``layout``: the env's (default: ``DEFAULT_LAYOUT``).
    """
    from wmrmoe_ray.core.layout import DEFAULT_LAYOUT, present

    layout = layout or DEFAULT_LAYOUT
    phys = layout.to_physical(obs)
    now = phys[ts]
    out: dict[str, np.ndarray] = {}
    for k in steps:
        if k > decoded.shape[1]:
            continue
        idx = ts + k
        inside = idx < len(obs)
        real = np.full_like(now, np.nan)
        real[inside] = phys[idx[inside]]
        norm = obs[np.minimum(idx, len(obs) - 1)]
        held = inside & present(norm[:, 10], norm[:, 11])
        model = layout.to_physical(recon if k == 0 else decoded[:, k - 1])
        for name, (col, vel) in DECODED.items():
            mask = held if name.startswith("nb0") else inside
            cv = now[:, col] + (now[:, vel] * k * dt if vel is not None else 0.0)
            for who, value in (("model", model[:, col]), ("cv", cv)):
                err = np.abs(value - real[:, col])
                err[~mask] = np.nan
                out[f"err/{who}/k{k}/{name}"] = err
    return out


def decode_error_means(pred: dict[str, np.ndarray]) -> dict[str, float]:
    """Mean of every ``err/...`` array over the start points where it is defined."""
    return {
        key: float(np.nanmean(v)) if np.isfinite(v).any() else math.nan
        for key, v in pred.items()
        if key.startswith("err/")
    }


def constant_velocity_predictions(
    obs: np.ndarray, horizon: int, gamma_c: float, env_cfg: Any
) -> dict[str, np.ndarray]:
    """Constant-velocity extrapolation of the observed scene (module docstring), ``obs (n, D)``."""
    from wmrmoe_ray.core.layout import FEATURES_PER_VEHICLE, VEHICLE_LENGTH, VEHICLE_WIDTH
    from wmrmoe_ray.core.layout import present as layout_present
    from wmrmoe_ray.envs.risk import drf_cost
    from wmrmoe_ray.envs.scene import Scene

    layout = env_cfg.layout()
    raw = layout.to_physical(obs)
    k = layout.n_neighbours
    nb_norm = obs[:, FEATURES_PER_VEHICLE:].reshape(-1, k, FEATURES_PER_VEHICLE)
    present = layout_present(nb_norm[..., 4], nb_norm[..., 5])
    nb = raw[:, FEATURES_PER_VEHICLE:].reshape(-1, k, FEATURES_PER_VEHICLE)
    dt = 1.0 / env_cfg.policy_frequency
    left, right = layout.road_edges
    cost_cfg = env_cfg.cost
    disc = gamma_c ** np.arange(horizon)
    dc = np.zeros(len(obs))
    col = np.zeros(len(obs), dtype=bool)
    event = np.zeros(len(obs), dtype=bool)
    for i in range(len(obs)):
        y, vx, vy = raw[i, 1], raw[i, 2], raw[i, 3]
        heading = math.atan2(raw[i, 5], raw[i, 4])
        m = present[i]
        rel, dv = nb[i, m, 0:2], nb[i, m, 2:4]
        nb_heading = np.arctan2(nb[i, m, 5], nb[i, m, 4])
        nb_speed = np.hypot(vx + dv[:, 0], vy + dv[:, 1])
        for step in range(horizon):
            tau = (step + 1) * dt
            ego = np.array([vx * tau, y + vy * tau])
            rel_k = rel + dv * tau
            scene = Scene(
                ego_position=ego,
                ego_heading=heading,
                ego_speed=math.hypot(vx, vy),
                position=ego + rel_k,
                heading=nb_heading,
                speed=nb_speed,
            )
            hit = bool(((np.abs(rel_k[:, 0]) < VEHICLE_LENGTH) & (np.abs(rel_k[:, 1]) < VEHICLE_WIDTH)).any())
            off_road = not left <= ego[1] <= right
            c = drf_cost(scene, layout, cost_cfg) + cost_cfg.c_col * hit + cost_cfg.c_out * off_road
            dc[i] += disc[step] * c
            if hit or off_road:
                col[i] = hit
                event[i] = True
                break
    return {"dc": dc, "collision": col, "event": event}


# -- figures ----------------------------------------------------------------------------------------
def _ranks(x: np.ndarray) -> np.ndarray:
    import pandas as pd

    return pd.Series(x).rank(method="average").to_numpy()


def spearman(pred: np.ndarray, real: np.ndarray) -> float:
    """Pearson correlation of average ranks; NaN when either side is constant."""
    rp, rr = _ranks(pred), _ranks(real)
    if rp.std() == 0 or rr.std() == 0:
        return math.nan
    return float(np.corrcoef(rp, rr)[0, 1])


def auroc(score: np.ndarray, label: np.ndarray) -> float:
    """Mann-Whitney AUROC with ties counted half; NaN without both classes."""
    label = label.astype(bool)
    n_pos, n_neg = int(label.sum()), int((~label).sum())
    if n_pos == 0 or n_neg == 0:
        return math.nan
    r = _ranks(score)
    return float((r[label].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def pre_collision_cost(pred: np.ndarray, real: np.ndarray, pre: np.ndarray) -> dict[str, float]:
    """Mean predicted and realised H-step cost over the start points ``pre`` (a collision within
    the window) and ``predicted / realised``; NaN without such points or with zero realised cost."""
    pre = pre.astype(bool)
    if not pre.any():
        return {"predicted": math.nan, "realised": math.nan, "ratio": math.nan}
    p, r = float(pred[pre].mean()), float(real[pre].mean())
    return {"predicted": p, "realised": r, "ratio": p / r if r > 0 else math.nan}


def risk_figures(pred: np.ndarray, real: np.ndarray, label: np.ndarray) -> dict[str, Any]:
    """Checkpoint-mode figures of one predictor: ``pred``, ``real`` H-step costs, ``label`` = a
    collision within the window, all ``(n,)`` over the same start points."""
    assert pred.shape == real.shape == label.shape, (pred.shape, real.shape, label.shape)
    pre = pre_collision_cost(pred, real, label)
    other = pre_collision_cost(pred, real, ~label.astype(bool))
    return {
        "auroc_collision_window": auroc(pred, label),
        "pre_collision_predicted_cost": pre["predicted"],
        "pre_collision_realised_cost": pre["realised"],
        "pre_collision_ratio": pre["ratio"],
        "other_predicted_cost": other["predicted"],
        "other_realised_cost": other["realised"],
        "spearman": spearman(pred, real),
        "mae_discounted_cost": float(np.abs(pred - real).mean()),
    }


def policy_targets_met(figures: dict[str, Any]) -> dict[str, bool]:
    """Pass/fail of :data:`POLICY_TARGETS` (NaN fails)."""
    return {
        "auroc": bool(figures["auroc_collision_window"] >= POLICY_TARGETS["auroc"]),
        "pre_collision_ratio": bool(figures["pre_collision_ratio"] >= POLICY_TARGETS["pre_collision_ratio"]),
    }


def collision_within(ep: dict[str, np.ndarray], ts: np.ndarray, window: int) -> np.ndarray:
    """``(n,)`` bool: a collision on arriving at one of ``o_{t+1} .. o_{t+window}``."""
    crashed = ep["crashed"]
    return np.asarray([bool(crashed[t + 1 : t + 1 + window].any()) for t in ts], dtype=bool)


def predict_heldout(
    wm: Any,
    episodes: list[dict[str, np.ndarray]],
    horizon: int,
    gamma_c: float,
    samples: int,
    stride: int,
    seed: int,
    env_cfg: Any,
    progress: bool,
    window: int | None = None,
) -> dict[str, dict[str, np.ndarray]]:
    """Real targets and both predictors' figures at every start point, concatenated over episodes.

    With ``window``, a start point also needs its label window ``t+1..t+window`` inside the
    episode (or ending at its termination), and ``real["collision_window"]`` is that label.
    """
    from tqdm import tqdm

    need = horizon if window is None else max(horizon, window)
    layout = env_cfg.layout()
    episode_of: list[np.ndarray] = []
    real: dict[str, list[np.ndarray]] = {"dc": [], "collision": [], "event": [], "steps_to_collision": []}
    if window is not None:
        real["collision_window"] = []
    wm_p: dict[str, list[np.ndarray]] = defaultdict(list)
    cv_p: dict[str, list[np.ndarray]] = {"dc": [], "collision": [], "event": []}
    for i, ep in enumerate(tqdm(episodes, desc="open-loop evaluation", disable=not progress)):
        ts = start_points(ep, need, stride)
        if ts.size == 0:
            continue
        episode_of.append(np.full(ts.size, i))
        targets = real_targets(ep, ts, horizon, gamma_c)
        if window is not None:
            targets["collision_window"] = collision_within(ep, ts, window)
        wm_pred = world_model_predictions(wm, ep, ts, horizon, gamma_c, samples, seed + i)
        recon, decoded = wm_pred.pop("recon"), wm_pred.pop("decoded")
        wm_pred.update(decode_errors(ep["obs"], ts, recon, decoded, layout, 1.0 / env_cfg.policy_frequency))
        for d, src in (
            (real, targets),
            (wm_p, wm_pred),
            (cv_p, constant_velocity_predictions(ep["obs"][ts], horizon, gamma_c, env_cfg)),
        ):
            for key, value in src.items():
                d[key].append(value)
    if not real["dc"]:
        raise UsageError("no held-out start point has a full window; collect more or longer episodes.")
    return {
        "episode": {"index": np.concatenate(episode_of)},
        "real": {k: np.concatenate(v) for k, v in real.items()},
        "world_model": {k: np.concatenate(v) for k, v in wm_p.items()},
        "constant_velocity": {k: np.concatenate(v) for k, v in cv_p.items()},
    }


def evaluate(
    wm: Any,
    episodes: list[dict[str, np.ndarray]],
    horizon: int,
    gamma_c: float,
    samples: int,
    stride: int,
    seed: int,
    env_cfg: Any,
    progress: bool,
    bootstrap: int = 0,
) -> dict[str, Any]:
    t0 = time.perf_counter()
    pr = predict_heldout(wm, episodes, horizon, gamma_c, samples, stride, seed, env_cfg, progress)
    r, w, c = pr["real"], pr["world_model"], pr["constant_velocity"]
    intervals = _bootstrap(pr["episode"]["index"], r, w["dc"], c["dc"], bootstrap, seed)
    return {
        "start_points": len(r["dc"]),
        "bootstrap_95": intervals,
        "positives_collision": int(r["collision"].sum()),
        "positives_collision_or_departure": int(r["event"].sum()),
        "real_discounted_cost_mean": float(r["dc"].mean()),
        "eval_wall_s": time.perf_counter() - t0,
        "world_model": {
            "spearman": spearman(w["dc"], r["dc"]),
            "auroc_collision": auroc(w["dc"], r["collision"]),
            "auroc_collision_by_termination": auroc(w["termination"], r["collision"]),
            "auroc_collision_or_departure": auroc(w["dc"], r["event"]),
            "mae_discounted_cost": float(np.abs(w["dc"] - r["dc"]).mean()),
            "predicted_discounted_cost_mean": float(w["dc"].mean()),
        },
        "decode_errors": decode_error_means(w),
        "crash_steps": crash_step_recognition(wm, episodes, seed),
        "auroc_by_steps_to_collision": {
            "world_model": auroc_by_lead(w["dc"], r["steps_to_collision"], horizon),
            "constant_velocity": auroc_by_lead(c["dc"], r["steps_to_collision"], horizon),
        },
        "constant_velocity": {
            "spearman": spearman(c["dc"], r["dc"]),
            "auroc_collision": auroc(c["dc"], r["collision"]),
            "auroc_collision_or_departure": auroc(c["dc"], r["event"]),
            "mae_discounted_cost": float(np.abs(c["dc"] - r["dc"]).mean()),
            "predicted_discounted_cost_mean": float(c["dc"].mean()),
            "predicted_collision_rate": float(c["collision"].mean()),
        },
    }


def _bootstrap(
    episode: np.ndarray,
    real: dict[str, np.ndarray],
    wm_dc: np.ndarray,
    cv_dc: np.ndarray,
    n: int,
    seed: int,
) -> dict[str, Any]:
    """95 % percentile intervals over ``n`` resamples of whole held-out *episodes* (start points
    of one episode are strongly correlated, so resampling them singly would overstate precision)."""
    figures: dict[str, Any] = {}
    for p, dc in (("world_model", wm_dc), ("constant_velocity", cv_dc)):
        figures[f"{p}/spearman"] = lambda idx, dc=dc: spearman(dc[idx], real["dc"][idx])
        figures[f"{p}/auroc_collision"] = lambda idx, dc=dc: auroc(dc[idx], real["collision"][idx])
    return bootstrap_intervals(episode, figures, n, seed)


def bootstrap_intervals(episode: np.ndarray, figures: dict[str, Any], n: int, seed: int) -> dict[str, Any]:
    """95 % percentile intervals of ``figures[name](rows) -> float`` over ``n`` episode resamples."""
    if n <= 0:
        return {}
    rng = np.random.default_rng(seed)
    ids = np.unique(episode)
    rows = {e: np.flatnonzero(episode == e) for e in ids}
    draws: dict[str, list[float]] = {name: [] for name in figures}
    for _ in range(n):
        idx = np.concatenate([rows[e] for e in rng.choice(ids, size=ids.size, replace=True)])
        for name, figure in figures.items():
            draws[name].append(figure(idx))
    out: dict[str, Any] = {"resamples": n, "unit": "held-out episode"}
    for key, values in draws.items():
        v = np.asarray(values, dtype=np.float64)
        v = v[np.isfinite(v)]
        out[key] = [float(np.percentile(v, 2.5)), float(np.percentile(v, 97.5))] if v.size else None
    return out


def markdown(results: dict[str, Any]) -> str:
    ev = results["evaluation"]
    tr = results["training"]

    def f(x: float) -> str:
        return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3f}"

    lines = [
        "# World-model offline check",
        "",
        f"Open-loop horizon H = {results['horizon']}, gamma_c = {results['gamma_c']}, "
        f"{results['samples']} latent samples per start point; {ev['start_points']} held-out start points "
        f"({ev['positives_collision']} with a collision within H, "
        f"{ev['positives_collision_or_departure']} with a collision or departure).",
        "",
        "| predictor | Spearman (H-step disc. cost) | AUROC collision within H "
        "| AUROC collision or departure |",
        "|---|---|---|---|",
    ]
    for name, key in (("RSSM world model", "world_model"), ("constant velocity", "constant_velocity")):
        m = ev[key]
        ci = ev.get("bootstrap_95", {})

        def with_ci(value: float, name: str, ci: dict[str, Any] = ci, key: str = key) -> str:
            lo_hi = ci.get(f"{key}/{name}")
            return f(value) + (f" [{lo_hi[0]:.3f}, {lo_hi[1]:.3f}]" if lo_hi else "")

        cells = [
            with_ci(m["spearman"], "spearman"),
            with_ci(m["auroc_collision"], "auroc_collision"),
            f(m["auroc_collision_or_departure"]),
        ]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Brackets: 95 % bootstrap intervals over held-out episodes." if ev.get("bootstrap_95") else "",
        "",
        f"Targets: Spearman >= {TARGETS['spearman']}, AUROC >= {TARGETS['auroc']} "
        f"(met: {results['targets_met']}).",
        "",
        (
            f"Training: {tr['updates']} updates of {results['world_model_config']['batch_size']} x "
            f"{results['world_model_config']['seq_len']} on {results['data']['train']['steps']} steps "
            f"({results['data']['train']['episodes']} episodes) in {tr['wall_s']:.0f} s "
            f"({tr['updates_per_s']:.2f} updates/s, {results['threads']} thread(s))."
            if "loaded_from" not in tr
            else f"Model loaded from {tr['loaded_from']} (not trained in this run)."
        ),
        f"Held-out: {results['data']['heldout']['steps']} steps in {results['data']['heldout']['episodes']} "
        f"episodes ({results['data']['heldout']['collisions']} collisions, "
        f"{results['data']['heldout']['road_departures']} road departures).",
        "",
        *decode_error_table(ev.get("decode_errors", {})),
        *lead_table(ev.get("auroc_by_steps_to_collision", {})),
        *crash_step_table(ev.get("crash_steps")),
    ]
    return "\n".join(lines)


def lead_table(by_lead: dict[str, dict[str, dict[str, float]]]) -> list[str]:
    """Markdown rows: the AUROC by steps to the collision, the model's beside constant velocity."""
    if not by_lead:
        return []
    lines = [
        "AUROC by steps to the collision (positives k steps ahead against every start point with no "
        "collision within H):",
        "",
        "| k (steps) | positives | world model | constant velocity |",
        "|---|---|---|---|",
    ]
    for bucket, fig in by_lead["world_model"].items():
        cv = by_lead["constant_velocity"][bucket]["auroc"]
        lines.append(f"| {bucket} | {fig['positives']} | {fig['auroc']:.3f} | {cv:.3f} |")
    return [*lines, ""]


def decode_error_table(errors: dict[str, float]) -> list[str]:
    """Markdown rows: mean absolute decoded error per step k, the model's beside constant velocity."""
    if not errors:
        return []
    ks = sorted({int(key.split("/")[2][1:]) for key in errors})
    head = " | ".join(f"{q} model / CV" for q in DECODED)
    lines = [
        "Decoded observation against the real one (mean absolute error; k = 0: the posterior's "
        "reconstruction; nb0: the nearest neighbour slot where it holds a vehicle):",
        "",
        f"| k | {head} |",
        "|---" * (1 + len(DECODED)) + "|",
    ]
    for k in ks:
        model = [errors.get(f"err/model/k{k}/{q}", math.nan) for q in DECODED]
        cv = [errors.get(f"err/cv/k{k}/{q}", math.nan) for q in DECODED]
        cells = [f"{m:.2f} / {c:.2f}" for m, c in zip(model, cv, strict=True)]
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    return [*lines, ""]


# -- checkpoint mode (--policy) ---------------------------------------------------------------------
_AGENTS: dict[str, tuple[Any, float]] = {}  # per process: checkpoint dir -> (agent, lambda)


def _load_model(path: str) -> tuple[Any, Any]:
    """``(world-model config, world model)`` of a ``world_model.pt`` or of a checkpoint's method."""
    import torch

    from wmrmoe_ray.core.strict_config import from_mapping
    from wmrmoe_ray.core.world_model import RSSMWorldModel, WorldModelConfig

    if Path(path).is_dir():
        from wmrmoe_ray.rllib.policy_file import resolve_checkpoint_dir

        agent, cfg, _, _ = _load_agent(resolve_checkpoint_dir(path))
        return cfg.world_model, agent.parts.world_model
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    wm_cfg = from_mapping(WorldModelConfig, ckpt["config"])
    wm = RSSMWorldModel(wm_cfg)
    wm.load_state_dict(ckpt["state_dict"])
    return wm_cfg, wm


def _load_agent(ckpt_dir: str) -> tuple[Any, Any, float, dict[str, Any]]:
    """``(agent, method config, lambda, env config)`` of a checkpoint; ValueError names the problem."""
    from wmrmoe_ray.eval.checkpoint_policy import build_agent
    from wmrmoe_ray.rllib.policy_file import POLICY_FILE, load_policy_payload

    payload = load_policy_payload(ckpt_dir)
    try:
        agent, cfg, lam = build_agent(payload)
    except (KeyError, RuntimeError, TypeError, ValueError) as exc:  # missing or mismatched tensors
        raise ValueError(
            f"{ckpt_dir}/{POLICY_FILE} does not build the method ({exc}); use another checkpoint."
        ) from None
    agent.parts.world_model.eval()
    _AGENTS[ckpt_dir] = (agent, lam)
    return agent, cfg, lam, dict(payload.get("env_config") or {})


def prepare_policy(args: argparse.Namespace) -> dict[str, Any]:
    """Checkpoint mode: every check, and the checkpoint loaded, before any episode runs."""
    from wmrmoe_ray.core.strict_config import from_mapping
    from wmrmoe_ray.envs.config import CMDPConfig
    from wmrmoe_ray.eval.seeds import BANK_SIZE, MAX_BANK
    from wmrmoe_ray.offline.collect import MAX_SEED, CollectConfig
    from wmrmoe_ray.rllib.policy_file import POLICY_FILE, resolve_checkpoint_dir

    stray = _explicit(args, TRAINING_ONLY)
    if stray:
        raise UsageError(f"{', '.join(stray)} do not apply with --policy (its world model is not retrained).")
    checks = [
        (args.episodes >= 1, f"--episodes {args.episodes}: give at least 1."),
        (args.min_collisions >= 0, f"--min-collisions {args.min_collisions}: give 0 or more."),
        (
            args.episodes <= args.max_episodes <= BANK_SIZE,
            f"--max-episodes {args.max_episodes}: use --episodes ({args.episodes}) .. {BANK_SIZE}.",
        ),
        (args.noise >= 0.0, f"--noise {args.noise}: give a std >= 0."),
        (1 <= args.collision_window <= 100, f"--collision-window {args.collision_window}: use 1..100."),
        (0 <= args.seed_bank <= MAX_BANK, f"--seed-bank {args.seed_bank}: use 0..{MAX_BANK}."),
        (0 <= args.seed <= MAX_SEED, f"--seed {args.seed}: use 0..{MAX_SEED}."),
        (args.workers >= 1, "--workers must be >= 1."),
        (args.threads >= 1, "--threads must be >= 1."),
        (args.horizon is None or 1 <= args.horizon <= 100, f"--horizon {args.horizon}: use 1..100."),
        (
            args.gamma_c is None or 0.0 < args.gamma_c <= 1.0,
            f"--gamma-c {args.gamma_c}: use a value in (0, 1].",
        ),
        (args.samples >= 1, "--samples must be >= 1."),
        (args.eval_stride >= 1, "--eval-stride must be >= 1."),
        (args.bootstrap >= 0, "--bootstrap must be >= 0."),
    ]
    for ok, msg in checks:
        if not ok:
            raise UsageError(msg)
    if not Path(args.policy).exists():
        raise UsageError(f"--policy {args.policy} does not exist; give a `wmrmoe train --out` directory.")
    ckpt_dir = resolve_checkpoint_dir(args.policy)
    if not (Path(ckpt_dir) / POLICY_FILE).is_file():
        raise UsageError(
            f"--policy {args.policy}: no {POLICY_FILE} there or in its checkpoint/; "
            "give a `wmrmoe train --out` directory."
        )
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is a file; pass a directory.")
    existing = [f for f in POLICY_RESULT_FILES if (out / f).exists()]
    if existing and not args.overwrite:
        raise UsageError(f"--out {out} already holds {', '.join(existing)}; pass --overwrite or another dir.")
    try:
        agent, cfg, lam, ckpt_env = _load_agent(ckpt_dir)
    except ValueError as exc:
        raise UsageError(f"--policy {args.policy}: {exc}") from None
    overrides = parse_assignments(args.collect_set, "--collect-set", "env.vehicles_count=30")
    env = {**ckpt_env, **overrides.pop("env", {})}
    env.pop("density", None)  # --density decides
    env_cfg = CMDPConfig.from_dict(env, density=args.density)  # raises on a bad density or key
    collect_cfg = None
    if args.behaviour == "collect":
        base = {"densities": [args.density], "noise_std": [args.noise, args.noise], "env": env}
        collect_cfg = from_mapping(CollectConfig, {**base, **overrides})
    elif overrides:
        raise UsageError(
            f"--collect-set {', '.join(sorted(overrides))}: behaviour settings apply to --behaviour "
            "collect; with explore or plan only env.KEY=VALUE is read."
        )
    return {
        "out": out,
        "checkpoint": ckpt_dir,
        "agent": agent,
        "method": cfg,
        "lagrange_lambda": lam,
        "checkpoint_env": ckpt_env,
        "env": env,
        "env_cfg": env_cfg,
        "collect": collect_cfg,
        "horizon": cfg.planner.horizon if args.horizon is None else args.horizon,
        "gamma_c": cfg.planner.gamma_c if args.gamma_c is None else args.gamma_c,
    }


def run_agent_episode(
    agent: Any,
    lagrange_lambda: float,
    env_config: dict[str, Any],
    env_seed: int,
    mode: str,
    noise: float,
    seed: int,
) -> list[dict[str, Any]]:
    """One episode with the checkpoint's agent (``mode`` ``explore`` or ``plan``, plus Gaussian
    ``noise``); rows as in :mod:`wmrmoe_ray.offline.collect`. Its generator follows
    ``(seed, env_seed)`` only, so the episode does not depend on the worker that ran it."""
    import torch

    from wmrmoe_ray.envs.highway_cmdp import HighwayCMDPEnv

    env = HighwayCMDPEnv(config=env_config)
    gen = torch.Generator().manual_seed(seed * 1_000_003 + env_seed)
    state = agent.initial_state(1)
    first = torch.ones(1, dtype=torch.bool)
    obs, info = env.reset(seed=env_seed)
    base = {"split": "heldout", "episode": env_seed, "density": env_config["density"], "behaviour": mode}
    rows: list[dict[str, Any]] = []
    prev_action, reward, cost, info = np.zeros(2), 0.0, 0.0, {}
    t = 0
    while True:
        action, state, _ = agent.step(
            state,
            torch.as_tensor(obs, dtype=torch.float32)[None],
            first,
            lagrange_lambda=lagrange_lambda,
            generator=gen,
            mode=mode,
            noise=noise,
        )
        first = torch.zeros(1, dtype=torch.bool)
        a = action[0].numpy().astype(np.float64)
        rows.append(_row(base, t, obs, prev_action, a, reward, cost, info, is_last=False, cont=1.0))
        obs, reward, terminated, truncated, info = env.step(a)
        prev_action, cost, t = a, float(info["cost"]), t + 1
        if terminated or truncated:
            last = _row(
                base, t, obs, prev_action, np.zeros(2), reward, cost, info, True, 0.0 if terminated else 1.0
            )
            rows.append(last)
            break
    env.close()
    return rows


def _row(
    base: dict[str, Any],
    t: int,
    obs: np.ndarray,
    prev_action: np.ndarray,
    action: np.ndarray,
    reward: float,
    cost: float,
    info: dict[str, Any],
    is_last: bool,
    cont: float,
) -> dict[str, Any]:
    return {
        **base,
        "t": t,
        "obs": np.asarray(obs, dtype=np.float32).tolist(),
        "prev_action": prev_action.astype(np.float32).tolist(),
        "action": action.astype(np.float32).tolist(),
        "reward": float(reward),
        "cost": float(cost),
        "cost_drf": float(info.get("cost_drf", 0.0)),
        "crashed": bool(info.get("crashed", False)),
        "offroad": bool(info.get("offroad", False)),
        "is_first": t == 0,
        "is_last": is_last,
        "cont": cont,
    }


def _heldout_job(job: dict[str, Any]) -> list[list[dict[str, Any]]]:
    """Episodes ``job["indices"]`` of the evaluation seed list (one worker's share of a wave)."""
    import torch

    from wmrmoe_ray.offline.collect import run_episode

    torch.set_num_threads(1)
    out = []
    for i in job["indices"]:
        env_seed = job["seeds"][i]
        if job["behaviour"] == "collect":
            out.append(run_episode(job["collect"], job["seed"], i, True, env_seed=env_seed))
            continue
        if job["checkpoint"] not in _AGENTS:
            _load_agent(job["checkpoint"])
        agent, lam = _AGENTS[job["checkpoint"]]
        out.append(
            run_agent_episode(agent, lam, job["env"], env_seed, job["behaviour"], job["noise"], job["seed"])
        )
    return out


def collect_heldout(
    plan: dict[str, Any], args: argparse.Namespace, progress: bool
) -> list[list[dict[str, Any]]]:
    """Episodes on evaluation seeds ``0, 1, ...`` of ``--seed-bank`` until there are ``--episodes``
    and ``--min-collisions`` collisions, or ``--max-episodes``. Episodes run in waves; the stop
    rule is applied in seed order, so the result does not depend on ``--workers``."""
    from concurrent.futures import ProcessPoolExecutor

    from tqdm import tqdm

    from wmrmoe_ray.eval.seeds import eval_seeds

    seeds = eval_seeds(args.max_episodes, args.seed_bank)
    job = {
        "behaviour": args.behaviour,
        "checkpoint": plan["checkpoint"],
        "collect": plan["collect"],
        "env": {**plan["env"], "density": args.density},
        "noise": args.noise,
        "seed": args.seed,
        "seeds": seeds,
    }
    workers = args.workers
    episodes: list[list[dict[str, Any]]] = []
    collisions, nxt = 0, 0

    def enough() -> bool:
        return len(episodes) >= args.episodes and collisions >= args.min_collisions

    bar = tqdm(total=args.max_episodes, desc="collect heldout episodes", disable=not progress)
    pool = ProcessPoolExecutor(workers) if workers > 1 else None
    try:
        while nxt < len(seeds) and not enough():
            wave = list(range(nxt, min(nxt + 2 * workers, len(seeds))))
            nxt += len(wave)
            chunks = [{**job, "indices": wave[w::workers]} for w in range(workers) if wave[w::workers]]
            results = list(pool.map(_heldout_job, chunks)) if pool else [_heldout_job(c) for c in chunks]
            ordered = sorted(
                (i, ep)
                for c, eps in zip(chunks, results, strict=True)
                for i, ep in zip(c["indices"], eps, strict=True)
            )
            for _, ep in ordered:
                if enough():
                    break
                episodes.append(ep)
                collisions += int(ep[-1]["crashed"])
                bar.update(1)
                bar.set_postfix(collisions=collisions)
    finally:
        bar.close()
        if pool is not None:
            pool.shutdown()
    return episodes


def evaluate_policy(
    wm: Any,
    episodes: list[dict[str, np.ndarray]],
    horizon: int,
    gamma_c: float,
    window: int,
    args: argparse.Namespace,
    env_cfg: Any,
) -> dict[str, Any]:
    """Checkpoint-mode figures (module docstring) for the world model and the reference."""
    t0 = time.perf_counter()
    pr = predict_heldout(
        wm,
        episodes,
        horizon,
        gamma_c,
        args.samples,
        args.eval_stride,
        args.seed,
        env_cfg,
        not args.no_progress,
        window,
    )
    real, label = pr["real"]["dc"], pr["real"]["collision_window"]
    out: dict[str, Any] = {
        "start_points": int(real.size),
        "pre_collision_start_points": int(label.sum()),
        "real_discounted_cost_mean": float(real.mean()),
    }
    figures: dict[str, Any] = {}
    for name in ("world_model", "constant_velocity"):
        pred = pr[name]["dc"]
        out[name] = risk_figures(pred, real, label)
        figures[f"{name}/auroc_collision_window"] = lambda idx, p=pred: auroc(p[idx], label[idx])
        figures[f"{name}/pre_collision_ratio"] = lambda idx, p=pred: pre_collision_cost(
            p[idx], real[idx], label[idx]
        )["ratio"]
        figures[f"{name}/spearman"] = lambda idx, p=pred: spearman(p[idx], real[idx])
    out["world_model"]["auroc_collision_window_by_termination"] = auroc(
        pr["world_model"]["termination"], label
    )
    out["decode_errors"] = decode_error_means(pr["world_model"])
    out["crash_steps"] = crash_step_recognition(wm, episodes, args.seed)
    lead = pr["real"]["steps_to_collision"]
    out["auroc_by_steps_to_collision"] = {
        name: auroc_by_lead(pr[name]["dc"], lead, horizon) for name in ("world_model", "constant_velocity")
    }
    out["bootstrap_95"] = bootstrap_intervals(pr["episode"]["index"], figures, args.bootstrap, args.seed)
    out["eval_wall_s"] = time.perf_counter() - t0
    return out


def markdown_policy(results: dict[str, Any]) -> str:
    ev, data = results["evaluation"], results["data"]
    w, tg = results["collision_window"], results["targets"]
    ci = ev.get("bootstrap_95", {})

    def f(x: Any) -> str:
        return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3f}"

    def cell(m: dict[str, Any], key: str, name: str, figure: str, target: float | None = None) -> str:
        lo_hi = ci.get(f"{key}/{figure}")
        text = f(m[name]) + (f" [{lo_hi[0]:.3f}, {lo_hi[1]:.3f}]" if lo_hi else "")
        if target is not None:
            ok = isinstance(m[name], float) and m[name] >= target
            text += " **pass**" if ok else " **fail**"
        return text

    lines = [
        "# World-model check of a checkpoint",
        "",
        f"Checkpoint `{results['checkpoint']}`; open-loop H = {results['horizon']} "
        f"({results['horizon_source']}), "
        f"gamma_c = {results['gamma_c']}, {results['samples']} latent samples per start point. Held-out: "
        f"{data['heldout']['episodes']} episodes on evaluation seeds (bank {data['seed_bank']}), "
        f"{data['density']} density, behaviour `{data['behaviour']}` with noise {data['noise']}: "
        f"**collisions: {data['heldout']['collisions']}** (wanted >= {data['min_collisions']}"
        + ("" if data["min_collisions_reached"] else f"; NOT reached within {data['max_episodes']} episodes")
        + f"), {data['heldout']['road_departures']} road departures, {data['heldout']['steps']} steps.",
        "",
        f"{ev['start_points']} start points, {ev['pre_collision_start_points']} of them within {w} steps "
        "before a collision (pre-collision).",
        "",
        f"| predictor | AUROC, collision within {w} steps | pre-collision predicted H-step cost "
        "| pre-collision realised H-step cost | ratio predicted / realised | Spearman, H-step cost |",
        "|---|---|---|---|---|---|",
    ]
    for label, key in (("checkpoint world model", "world_model"), ("constant velocity", "constant_velocity")):
        m = ev[key]
        cells = [
            cell(m, key, "auroc_collision_window", "auroc_collision_window", tg["auroc"]),
            f(m["pre_collision_predicted_cost"]),
            f(m["pre_collision_realised_cost"]),
            cell(m, key, "pre_collision_ratio", "pre_collision_ratio", tg["pre_collision_ratio"]),
            cell(m, key, "spearman", "spearman"),
        ]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    met = results["targets_met"]
    lines += [
        "",
        "Brackets: 95 % bootstrap intervals over held-out episodes." if ci else "",
        "",
        f"Targets (world model): AUROC >= {tg['auroc']} ({'pass' if met['auroc'] else 'fail'}), "
        f"ratio >= {tg['pre_collision_ratio']} ({'pass' if met['pre_collision_ratio'] else 'fail'}). "
        f"Other start points: predicted {f(ev['world_model']['other_predicted_cost'])}, "
        f"realised {f(ev['world_model']['other_realised_cost'])} mean H-step cost.",
        "",
        *decode_error_table(ev.get("decode_errors", {})),
        *lead_table(ev.get("auroc_by_steps_to_collision", {})),
        *crash_step_table(ev.get("crash_steps")),
    ]
    return "\n".join(lines)


def run_policy(args: argparse.Namespace) -> dict[str, Any]:
    """Checkpoint mode: held-out episodes, then the checkpoint's world model judged on them."""
    import torch

    from wmrmoe_ray.core.strict_config import to_dict
    from wmrmoe_ray.offline.collect import write_episodes

    plan = prepare_policy(args)
    out: Path = plan["out"]
    t_start = time.perf_counter()
    threads = torch.get_num_threads()
    torch.set_num_threads(args.threads)
    try:
        eps = collect_heldout(plan, args, not args.no_progress)
        collect_wall = time.perf_counter() - t_start
        out.mkdir(parents=True, exist_ok=True)
        write_episodes(out / "heldout.parquet", eps)
        heldout = episodes_from_table(out / "heldout.parquet")
        stats = episode_stats(heldout)
        if stats["collisions"] < args.min_collisions:
            print(
                f"wm-check: note: {stats['collisions']} collisions in {stats['episodes']} episodes "
                f"(--max-episodes), fewer than --min-collisions {args.min_collisions}.",
                file=sys.stderr,
            )
        wm = plan["agent"].parts.world_model
        evaluation = evaluate_policy(
            wm, heldout, plan["horizon"], plan["gamma_c"], args.collision_window, args, plan["env_cfg"]
        )
    finally:
        torch.set_num_threads(threads)
    method = plan["method"]
    results = {
        "command": "wmrmoe wm-check --policy",
        "mode": "policy",
        "argv": list(sys.argv),
        "args": vars(args),
        "checkpoint": plan["checkpoint"],
        "horizon": plan["horizon"],
        "horizon_source": "checkpoint planner" if args.horizon is None else "--horizon",
        "gamma_c": plan["gamma_c"],
        "collision_window": args.collision_window,
        "samples": args.samples,
        "threads": args.threads,
        "targets": POLICY_TARGETS,
        "targets_met": policy_targets_met(evaluation["world_model"]),
        "data": {
            "dir": str(out),
            "heldout": stats,
            "behaviour": args.behaviour,
            "noise": args.noise,
            "density": args.density,
            "seed_bank": args.seed_bank,
            "seeds": [int(eps[0][0]["episode"]), int(eps[-1][0]["episode"])] if eps else [],
            "min_collisions": args.min_collisions,
            "min_collisions_reached": stats["collisions"] >= args.min_collisions,
            "max_episodes": args.max_episodes,
            "collect_wall_s": collect_wall,
        },
        "evaluation": evaluation,
        "world_model_config": to_dict(method.world_model),
        "planner": {
            "horizon": method.planner.horizon,
            "gamma_c": method.planner.gamma_c,
            "cost_budget": method.planner.cost_budget,
        },
        "lagrange_lambda": plan["lagrange_lambda"],
        "checkpoint_env_config": plan["checkpoint_env"],
        "env_config": to_dict(plan["env_cfg"]),
        "collect_config": None if plan["collect"] is None else to_dict(plan["collect"]),
        "parameters": int(sum(p.numel() for p in wm.parameters())),
        "host": {
            "machine": platform.machine(),
            "python": platform.python_version(),
            "torch": torch.__version__,
        },
        "wall_s": time.perf_counter() - t_start,
    }
    (out / "results.json").write_text(json.dumps(results, indent=2, default=_json_default) + "\n")
    (out / "results.md").write_text(markdown_policy(results))
    return results


# -- entry point ------------------------------------------------------------------------------------
def run(args: argparse.Namespace) -> dict[str, Any]:
    import torch

    from wmrmoe_ray.core.strict_config import to_dict
    from wmrmoe_ray.core.world_model import RSSMWorldModel
    from wmrmoe_ray.envs.config import CMDPConfig
    from wmrmoe_ray.offline.collect import collect, write_episodes

    if args.policy is not None:
        return run_policy(args)
    plan = prepare(args)
    out: Path = plan["out"]
    progress = not args.no_progress
    t_start = time.perf_counter()
    collect_wall = 0.0
    data_dir = plan["data"]
    if data_dir is None and args.model is None:
        out.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        for name, steps, heldout in (("train", args.steps, False), ("heldout", args.eval_steps, True)):
            if heldout and args.heldout is not None:
                continue
            eps = collect(plan["collect"], steps, args.seed, heldout, args.workers, progress)
            write_episodes(out / f"{name}.parquet", eps)
        collect_wall = time.perf_counter() - t0
        data_dir = out
    heldout_file = Path(args.heldout) if args.heldout is not None else data_dir / "heldout.parquet"
    train_file = None if data_dir is None else data_dir / "train.parquet"
    train_eps = episodes_from_table(train_file) if train_file is not None and train_file.exists() else []
    heldout_eps = episodes_from_table(heldout_file)
    train_stats, heldout_stats = episode_stats(train_eps), episode_stats(heldout_eps)
    if args.model is None and train_stats["steps"] < MIN_TRAIN_STEPS:
        print(
            f"wm-check: note: {train_stats['steps']} training steps < {MIN_TRAIN_STEPS}; "
            "this run does not have the acceptance size.",
            file=sys.stderr,
        )

    threads = torch.get_num_threads()
    torch.set_num_threads(args.threads)
    try:
        torch.manual_seed(args.seed)
        if args.model is None:
            wm = RSSMWorldModel(plan["wm"])
            training = train_world_model(
                wm, train_eps, args.train_updates, args.time_budget, args.seed, progress
            )
        else:
            wm = plan["model"][1]
            training = {"updates": 0, "wall_s": 0.0, "updates_per_s": math.nan, "loaded_from": args.model}
            training["history"] = []
        wm.eval()
        env_cfg = CMDPConfig.from_dict(plan["collect"].env)
        evaluation = evaluate(
            wm,
            heldout_eps,
            args.horizon,
            args.gamma_c,
            args.samples,
            args.eval_stride,
            args.seed,
            env_cfg,
            progress,
            args.bootstrap,
        )
    finally:
        torch.set_num_threads(threads)
    ev_wm = evaluation["world_model"]
    met = {
        "spearman": bool(ev_wm["spearman"] >= TARGETS["spearman"]),
        "auroc": bool(ev_wm["auroc_collision"] >= TARGETS["auroc"]),
        "train_steps": train_stats["steps"] >= MIN_TRAIN_STEPS,
    }
    results = {
        "command": "wmrmoe wm-check",
        "argv": list(sys.argv),
        "args": vars(args),
        "horizon": args.horizon,
        "gamma_c": args.gamma_c,
        "samples": args.samples,
        "threads": args.threads,
        "targets": TARGETS,
        "targets_met": met,
        "data": {
            "dir": None if data_dir is None else str(data_dir),
            "heldout_file": str(heldout_file),
            "train": train_stats,
            "heldout": heldout_stats,
            "collect_wall_s": collect_wall,
        },
        "training": {k: v for k, v in training.items() if k != "history"},
        "evaluation": evaluation,
        "world_model_config": to_dict(plan["wm"]),
        "collect_config": to_dict(plan["collect"]),
        "env_config": to_dict(CMDPConfig.from_dict(plan["collect"].env)),
        "parameters": int(sum(p.numel() for p in wm.parameters())),
        "host": {
            "machine": platform.machine(),
            "python": platform.python_version(),
            "torch": torch.__version__,
        },
        "wall_s": time.perf_counter() - t_start,
        "loss_history": training["history"],
    }
    out.mkdir(parents=True, exist_ok=True)
    torch.save({"config": to_dict(plan["wm"]), "state_dict": wm.state_dict()}, out / "world_model.pt")
    (out / "results.json").write_text(json.dumps(results, indent=2, default=_json_default) + "\n")
    (out / "results.md").write_text(markdown(results))
    return results


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def main(argv: list[str] | None = None) -> int:
    from wmrmoe_ray.core.strict_config import ConfigError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        results = run(args)
    except (UsageError, ConfigError) as exc:  # every check runs before any work
        print(f"wmrmoe wm-check: error: {exc}", file=sys.stderr)
        return 2
    policy_mode = results.get("mode") == "policy"
    print(markdown_policy(results) if policy_mode else markdown(results))
    files = POLICY_RESULT_FILES if policy_mode else RESULT_FILES
    print(f"results in {args.out}/ ({', '.join(files)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
