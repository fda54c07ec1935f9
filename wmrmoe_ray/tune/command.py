"""``wmrmoe tune FILE [--smoke] [--resume] [--address ADDR] [--out DIR]``."""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from pathlib import Path
from typing import Any

from wmrmoe_ray.cli.common import UsageError, add_assignments, parse_assignments


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "tune",
        help="run a sweep file from tune_configs/ on Ray Tune",
        description="Train every cell of a sweep on Ray Tune, evaluate each at the sweep's densities, "
        "and aggregate into episodes.parquet, results.parquet and summary.md under --out.",
    )
    p.add_argument("file", help="sweep file, e.g. tune_configs/seeds.yaml")
    p.add_argument("--smoke", action="store_true", help="apply the file's smoke: budgets (minutes)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted sweep in --out")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier sweep in --out")
    p.add_argument("--address", default=None, help="Ray cluster (host:port or auto); default: local")
    p.add_argument("--out", default=None, help="output directory (default: runs/<name>)")
    p.add_argument(
        "--storage",
        default=None,
        help="where Tune keeps trial checkpoints: a URI every node reaches (s3://bucket/path, "
        "gs://...) or a path on a filesystem shared by every node (NFS); default: --out/tune on this "
        "machine, refused on a cluster of several nodes (README 'On a cluster')",
    )
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="evaluation workers")
    add_assignments(
        p,
        "--spec-set",
        dest="spec_set",
        help="sweep-file override, e.g. --spec-set runners.num_env_runners=4 or --spec-set "
        "grid.planner.horizon=[10,15] (a grid key keeps its dots; repeatable)",
        what="sweep-file overrides KEY=VALUE",
    )
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_tune)


def prepare_tune(args: argparse.Namespace) -> dict[str, Any]:
    from wmrmoe_ray.cluster import check_address
    from wmrmoe_ray.core.strict_config import ConfigError
    from wmrmoe_ray.tune.spec import load_spec

    try:
        spec = load_spec(
            args.file,
            smoke=args.smoke,
            overrides=parse_assignments(args.spec_set, "--spec-set", flat_under=("grid",)),
        )
    except ConfigError as exc:
        raise UsageError(str(exc)) from None
    if args.workers < 1:
        raise UsageError(f"--workers {args.workers}: give at least 1.")
    out = Path(args.out or os.path.join("runs", spec.name + ("_smoke" if args.smoke else "")))
    has_outputs = any((out / name).exists() for name in ("sweep.json", "tune", "eval"))
    if args.resume and args.overwrite:
        raise UsageError("--resume and --overwrite contradict each other; pick one.")
    local_exp = args.storage is None and (out / "tune" / spec.name).exists()
    if args.resume and spec.kind == "train" and args.storage is None and not local_exp:
        raise UsageError(f"--resume: no sweep to continue in {out}; run without --resume to start one.")
    if has_outputs and not (args.resume or args.overwrite):
        raise UsageError(
            f"--out {str(out)!r} already holds a sweep; pass --resume to continue it, --overwrite to "
            "replace it, or choose another directory."
        )
    if args.resume:
        _check_same_spec(out, spec)
    if spec.kind == "eval":
        _check_eval_checkpoints(args.file, spec)
    check_address(args.address)
    return {"spec": spec, "out": out}


def _check_eval_checkpoints(file: str, spec: Any) -> None:
    """Every checkpoint of an eval sweep exists and takes every cell's settings (the search's end
    points stand in for its samples): built here, in milliseconds, before any episode runs."""
    import dataclasses

    from wmrmoe_ray.core.strict_config import ConfigError
    from wmrmoe_ray.eval.policies import resolve
    from wmrmoe_ray.tune.spec import cell_configs, cell_options

    env_cfg = cell_configs(spec, {})[1]
    for ckpt in spec.checkpoints:
        try:
            policy = resolve(ckpt)
        except ValueError as exc:
            raise UsageError(f"{file}: checkpoint {ckpt!r}: {exc}") from None
        if not (spec.grid or spec.search):
            continue
        for cell in spec.cells():
            try:
                dataclasses.replace(policy, options=cell_options(cell)).build(env_cfg)
            except (ConfigError, ValueError, TypeError) as exc:
                raise UsageError(f"{file}: checkpoint {ckpt!r} does not take {cell}: {exc}") from None


SPEC_FILE = "spec.json"  # the spec a sweep started with (--resume compares against it)


def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix: d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        out |= _flat(v, f"{prefix}.{k}" if prefix else str(k))
    return out


def spec_differences(before: dict[str, Any], now: dict[str, Any]) -> list[str]:
    """``key: old -> new`` for every leaf that differs between two spec dicts."""
    a, b = _flat(before), _flat(now)
    missing = object()
    return [
        f"{k}: {a.get(k, '(absent)')!r} -> {b.get(k, '(absent)')!r}"
        for k in sorted(set(a) | set(b))
        if a.get(k, missing) != b.get(k, missing)
    ]


def _with_defaults(saved: dict[str, Any]) -> dict[str, Any]:
    """A saved spec with the keys added since it was written at their defaults (so that a sweep
    started before a new setting existed resumes); as saved where it no longer parses."""
    import json

    from wmrmoe_ray.core.strict_config import ConfigError, from_mapping
    from wmrmoe_ray.tune.spec import SweepSpec, spec_dict

    try:
        return json.loads(json.dumps(spec_dict(from_mapping(SweepSpec, saved)), default=str))
    except (ConfigError, TypeError, ValueError):
        return saved


def _check_same_spec(out: Path, spec: Any) -> None:
    import json

    from wmrmoe_ray.tune.spec import spec_dict

    saved_file = out / SPEC_FILE
    if not saved_file.is_file():
        meta = out / "sweep.json"  # sweeps started before spec.json was written
        if not meta.is_file():
            return
        saved = json.loads(meta.read_text()).get("spec")
    else:
        saved = json.loads(saved_file.read_text())
    now = json.loads(json.dumps(spec_dict(spec), default=str))
    diff = spec_differences(_with_defaults(saved), now) if saved is not None else []
    if diff:
        raise UsageError(
            f"--resume: the sweep spec differs from the one {out} started with ("
            + "; ".join(diff[:8])
            + (f"; and {len(diff) - 8} more" if len(diff) > 8 else "")
            + "). Resume with the same file, --smoke and --spec-set, or start a new --out."
        )


def _check_storage(storage: str | None, ray: Any) -> None:
    """A local storage path works on one node only: a trial on another node could not persist its
    checkpoints there (Ray Tune syncs nothing to the head). Refuse before any trial starts."""
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    if storage is None and len(nodes) > 1:
        raise UsageError(
            f"the cluster has {len(nodes)} nodes and the sweep's checkpoints would go to --out on this "
            "node only, which trials on the other nodes cannot write; pass --storage with a URI every "
            "node reaches (s3://bucket/path, gs://bucket/path) or a path on a filesystem shared by "
            "every node (e.g. NFS mounted at the same place)."
        )


def _check_capacity(spec: Any, ray: Any) -> None:
    """Refuse, before any trial starts, a sweep whose trial the cluster can never place (Tune would
    leave it pending forever with a warning a minute)."""
    from wmrmoe_ray.tune.sweep import trial_cpus

    total = ray.cluster_resources()
    need = {"CPU": float(trial_cpus(spec))}
    if spec.runners.rollout_resource:
        need[spec.runners.rollout_resource] = float(spec.runners.num_env_runners)
    short = {k: (v, float(total.get(k, 0.0))) for k, v in need.items() if float(total.get(k, 0.0)) < v}
    if short:
        what = "; ".join(f"{k}: {v:g} per trial, the cluster has {have:g}" for k, (v, have) in short.items())
        raise UsageError(
            f"one trial of this sweep cannot be placed on the cluster ({what}): each trial takes 1 CPU "
            f"for its learner and 1 per env runner (runners.num_env_runners={spec.runners.num_env_runners}"
            + (f", each with 1 {spec.runners.rollout_resource!r}" if spec.runners.rollout_resource else "")
            + "). Lower runners.num_env_runners (--spec-set runners.num_env_runners=1) or add nodes."
        )


def cmd_tune(args: argparse.Namespace) -> int:
    from wmrmoe_ray.cluster import init_ray
    from wmrmoe_ray.tune.sweep import run_sweep, trial_cpus

    plan = prepare_tune(args)
    spec, out = plan["spec"], plan["out"]
    if args.overwrite and out.exists():
        for name in ("tune", "eval"):
            if (out / name).exists():
                shutil.rmtree(out / name)
        for name in ("sweep.json", "episodes.parquet", "results.parquet", "summary.md", SPEC_FILE):
            if (out / name).exists():
                (out / name).unlink()
    if not args.resume or not (out / SPEC_FILE).exists():
        import json

        from wmrmoe_ray.eval.outputs import write_json
        from wmrmoe_ray.tune.spec import spec_dict

        out.mkdir(parents=True, exist_ok=True)
        write_json(out / SPEC_FILE, json.loads(json.dumps(spec_dict(spec), default=str)))
    # a local runtime gets at least one trial's logical CPUs (its learner and env runners), as
    # `wmrmoe train` does: the main command's 2 runners + learner on a 2-core machine oversubscribe
    # it, and with only the cores' count Tune would leave the trial pending forever
    need = trial_cpus(spec) if spec.kind == "train" else 0
    ray = init_ray(args.address, num_cpus=max(os.cpu_count() or 1, need))
    try:
        if spec.kind == "train":
            _check_storage(args.storage, ray)
            _check_capacity(spec, ray)
        meta = run_sweep(
            spec,
            out,
            resume=args.resume,
            workers=args.workers,
            progress=not args.no_progress,
            smoke=args.smoke,
            storage=args.storage,
        )
    finally:
        ray.shutdown()
    print((out / "summary.md").read_text())
    done = (
        f"{len(meta['trials'])} trial(s)"
        if spec.kind == "train"
        else f"{len(meta['evaluations'])} evaluation(s) of {len(spec.checkpoints)} checkpoint(s)"
    )
    print(f"sweep {spec.name}: {done}, wall {meta['wall_s']:.0f} s, results in {out}/", file=sys.stderr)
    if meta["failed_trials"]:
        print(
            f"sweep {spec.name}: {len(meta['failed_trials'])} trial(s) failed for good and are left out "
            f"of the tables: {', '.join(meta['failed_trials'])} (errors in {out}/sweep.json and "
            "summary.md; --resume retries them)",
            file=sys.stderr,
        )
        return 1
    return 0
