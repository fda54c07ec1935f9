"""More world-model updates on a training checkpoint's own replay: is the model short of updates?

``wmrmoe wm-finetune --policy RUN --out DIR --updates N [--save-at 1000,3000] [--set KEY=VALUE]``

Loads a ``wmrmoe train`` checkpoint's world model and the replay buffer saved with it
(``algorithm_state.pkl``; the default ``--save-replay``), then makes ``N`` more world-model
updates (the ELBO of ``core/world_model.py`` alone: no actor, critic or router) on windows sampled
from that replay exactly as the learner samples them (the checkpoint's batch size, sequence
length, cost-prioritised and recency-mixed shares), with a fresh Adam at the checkpoint's learning
rate. At each ``--save-at`` mark it writes ``DIR/wm-<updates>.pt``, a ``world_model.pt`` that
``wmrmoe wm-check --model`` judges on any episodes (``--heldout``). ``--fresh`` trains a new model of
the same config from scratch on the same replay instead (what the data alone allows).

``--set KEY=VALUE`` changes a ``world_model`` loss or optimiser setting (``cost_weight=10``,
``lr=1e-3``, ``open_loop_horizon=15``); a size setting changes the parameters and needs ``--fresh``.

Nothing is trained into the checkpoint: it is read only. The manifest is checked before the
pickled state is loaded (``--trust-checkpoint`` skips that, as for ``wmrmoe train --resume``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pickle
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from wmrmoe_ray.cli.common import UsageError

STATE_FILE = "algorithm_state.pkl"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="wmrmoe wm-finetune", description=__doc__.splitlines()[0])
    p.add_argument("--policy", required=True, help="a `wmrmoe train` run directory or its checkpoint/")
    p.add_argument("--out", required=True, help="output directory (wm-<updates>.pt, results.json)")
    p.add_argument("--updates", type=int, default=6_000, help="world-model updates (%(default)s)")
    p.add_argument(
        "--save-at", default=None, help="comma-separated update counts to save at (default: --updates only)"
    )
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a world_model setting")
    p.add_argument("--fresh", action="store_true", help="train a new model from scratch on the replay")
    p.add_argument("--seed", type=int, default=0, help="sampling and initialisation seed (%(default)s)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (%(default)s)")
    p.add_argument("--trust-checkpoint", action="store_true", help="skip the checkpoint's manifest check")
    p.add_argument("--overwrite", action="store_true", help="replace results already in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _marks(args: argparse.Namespace) -> list[int]:
    if args.updates < 1:
        raise UsageError(f"--updates {args.updates}: give at least 1.")
    if args.save_at is None:
        return [args.updates]
    try:
        marks = sorted({int(m) for m in args.save_at.split(",") if m.strip()})
    except ValueError:
        raise UsageError(f"--save-at {args.save_at!r}: give update counts like 1000,3000.") from None
    bad = [m for m in marks if not 1 <= m <= args.updates]
    if not marks or bad:
        raise UsageError(f"--save-at {args.save_at!r}: each mark must lie in 1..--updates ({args.updates}).")
    return marks


def _world_model_config(base: Any, sets: Sequence[str]) -> tuple[Any, dict[str, Any]]:
    from wmrmoe_ray.cli.common import parse_assignments
    from wmrmoe_ray.core.strict_config import ConfigError, from_mapping
    from wmrmoe_ray.core.world_model import WorldModelConfig

    changes = parse_assignments(sets, "--set", example="cost_weight=10")
    try:
        cfg = from_mapping(WorldModelConfig, {**dataclasses.asdict(base), **changes}, prefix="world_model.")
    except ConfigError as exc:
        raise UsageError(f"--set: {exc}") from None
    return cfg, changes


def _check_shapes(cfg: Any, weights: dict[str, Any], changes: dict[str, Any]) -> None:
    """The checkpoint's weights must fit a model of ``cfg`` (a size setting changes them)."""
    from wmrmoe_ray.core.world_model import RSSMWorldModel

    shapes = {k: tuple(v.shape) for k, v in RSSMWorldModel(cfg).state_dict().items()}
    if shapes != {k: tuple(v.shape) for k, v in weights.items()}:
        raise UsageError(
            f"--set {', '.join(sorted(changes))}: the checkpoint's weights do not fit a model of these "
            "sizes; add --fresh to train a new model of that size on the replay."
        )


def _load_replay(ckpt: Path, trust: bool) -> dict[str, np.ndarray]:
    from wmrmoe_ray.rllib.manifest import ManifestError, verify_manifest

    state_file = ckpt / STATE_FILE
    if not state_file.is_file():
        raise UsageError(
            f"--policy: {ckpt} has no {STATE_FILE} (a snapshot holds the policy only); give a `wmrmoe "
            "train` run directory or its checkpoint/, whose state holds the replay."
        )
    if not trust:
        try:
            verify_manifest(ckpt)
        except ManifestError as exc:
            raise UsageError(f"--policy: {exc}") from None
    try:
        with state_file.open("rb") as f:
            state = pickle.load(f)
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError) as exc:
        raise UsageError(f"--policy: {state_file} cannot be read ({exc}); use another checkpoint.") from None
    replay = (state.get("wmrmoe") or {}).get("replay") if isinstance(state, dict) else None
    if not replay:
        raise UsageError(
            f"--policy: {ckpt} holds no replay (it was saved with --no-save-replay); "
            "fine-tune from a checkpoint saved with the default --save-replay."
        )
    return replay["rows"]


def prepare(args: argparse.Namespace) -> dict[str, Any]:
    """Every check, and the checkpoint and its replay loaded, before any update."""
    from wmrmoe_ray.offline.wm_check import _load_agent
    from wmrmoe_ray.rllib.policy_file import POLICY_FILE, resolve_checkpoint_dir

    marks = _marks(args)
    out = Path(args.out)
    if (out / "results.json").exists() and not args.overwrite:
        raise UsageError(f"--out {out} already holds results; pass --overwrite or choose another directory.")
    ckpt = Path(resolve_checkpoint_dir(args.policy))
    if not (ckpt / POLICY_FILE).is_file():
        raise UsageError(f"--policy {args.policy}: no {POLICY_FILE} there or in its checkpoint/.")
    try:
        agent, method, _, _ = _load_agent(str(ckpt))
    except ValueError as exc:
        raise UsageError(f"--policy: {exc}") from None
    cfg, changes = _world_model_config(method.world_model, args.set)
    weights = None if args.fresh else agent.parts.world_model.state_dict()
    if weights is not None:
        _check_shapes(cfg, weights, changes)
    rows = _load_replay(ckpt, args.trust_checkpoint)
    if len(rows["obs"]) < cfg.seq_len:
        raise UsageError(f"--policy: the replay holds {len(rows['obs'])} rows, fewer than one window.")
    return {
        "marks": marks,
        "out": out,
        "ckpt": ckpt,
        "cfg": cfg,
        "changes": changes,
        "weights": weights,
        "rows": rows,
        "training": method.training,
    }


def _replay(rows: dict[str, np.ndarray], cfg: Any, seed: int) -> Any:
    from wmrmoe_ray.core.world_model import BATCH_KEYS
    from wmrmoe_ray.rllib.replay import SequenceReplay

    extra = {k: (v.shape[1:], v.dtype) for k, v in rows.items() if k not in BATCH_KEYS}
    n = len(rows["obs"])
    replay = SequenceReplay(n, cfg.obs_dim, cfg.action_dim, columns=extra, seed=seed)
    rows = dict(rows)
    rows["is_first"] = np.asarray(rows["is_first"]).copy()
    rows["is_first"][0] = True  # the oldest row may sit mid-episode once the ring has wrapped
    replay.add_episode(rows)  # in saved order: oldest first, as the learner's ring holds them
    return replay


def finetune(plan: dict[str, Any], args: argparse.Namespace) -> dict[str, Any]:
    import torch

    from wmrmoe_ray.core.world_model import BATCH_KEYS, RSSMWorldModel
    from wmrmoe_ray.offline.wm_check import fit_world_model

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    cfg, tr = plan["cfg"], plan["training"]
    wm = RSSMWorldModel(cfg)
    if plan["weights"] is not None:
        wm.load_state_dict(plan["weights"])
    wm.train()
    replay = _replay(plan["rows"], cfg, args.seed)
    out = plan["out"]
    out.mkdir(parents=True, exist_ok=True)
    saved: list[str] = []

    def learner_windows() -> dict[str, Any]:
        b = replay.sample(
            cfg.batch_size,
            cfg.seq_len,
            cost_fraction=tr.cost_replay_fraction,
            cost_threshold=tr.cost_replay_threshold,
            recent_fraction=tr.recent_replay_fraction,
            recent_steps=tr.recent_replay_steps,
        )
        return {k: torch.as_tensor(b[k]) for k in BATCH_KEYS}

    def save_at_marks(done: int) -> None:
        if done in plan["marks"]:
            path = out / f"wm-{done}.pt"
            torch.save({"config": dataclasses.asdict(cfg), "state_dict": wm.state_dict()}, path)
            saved.append(path.name)

    fit = fit_world_model(
        wm, learner_windows, args.updates, None, not args.no_progress, "fine-tune world model", save_at_marks
    )
    return {"updates": fit["updates"], "wall_s": fit["wall_s"], "saved": saved, "history": fit["history"]}


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        plan = prepare(args)
    except UsageError as exc:
        print(f"wmrmoe wm-finetune: error: {exc}", file=sys.stderr)
        return 2
    n = len(plan["rows"]["obs"])
    start = "a fresh model" if args.fresh else "the checkpoint's world model"
    print(f"{plan['ckpt']}: {n} replay rows; {args.updates} updates of {start}", file=sys.stderr)
    result = finetune(plan, args)
    record = {
        "command": "wmrmoe wm-finetune " + " ".join(sys.argv[1:] if argv is None else argv),
        "policy": str(plan["ckpt"]),
        "fresh": args.fresh,
        "changes": plan["changes"],
        "replay_rows": n,
        "replay_cost_rows": int((plan["rows"]["cost"] >= plan["training"].cost_replay_threshold).sum()),
        "world_model_config": dataclasses.asdict(plan["cfg"]),
        "seed": args.seed,
        **result,
    }
    (plan["out"] / "results.json").write_text(json.dumps(record, indent=1) + "\n")
    print(f"saved {', '.join(result['saved'])} in {plan['out']} ({result['wall_s']:.0f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
