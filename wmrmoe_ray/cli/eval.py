"""``wmrmoe eval``: evaluate a policy on seeded episodes through the harness (Ray actors)."""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import sys
import time
from typing import Any

from wmrmoe_ray.cli.common import (
    UsageError,
    add_assignments,
    load_config_file,
    parse_assignments,
    refuse_renamed,
    versions,
)
from wmrmoe_ray.core.strict_config import deep_merge
from wmrmoe_ray.eval.harness import DEFAULT_BATCH as DEFAULT_EVAL_BATCH


# -- wmrmoe eval ------------------------------------------------------------------------------
def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "eval",
        help="evaluate a policy at one or more traffic densities",
        description="Evaluate a policy on the highway CMDP in parallel on Ray; writes "
        "episodes.parquet, summary.json, summary.md and run.json under --out.",
    )
    p.add_argument(
        "--policy",
        required=True,
        help="idm-mobil, random, or a checkpoint directory written by `wmrmoe train`",
    )
    p.add_argument(
        "--density",
        default="low,medium,high",
        help="comma-separated: low, medium, high, or multiples of rho0 (default: %(default)s)",
    )
    p.add_argument("--episodes", type=int, default=100, help="episodes per density (default: 100)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument(
        "--workers",
        type=int,
        default=os.cpu_count() or 1,
        help="parallel episode workers, one CPU each (default: CPUs here)",
    )
    p.add_argument(
        "--batch",
        type=int,
        default=DEFAULT_EVAL_BATCH,
        help="episodes of one density a worker steps together, one batched planning call per step "
        "(trained checkpoints; rule and random policies run one by one) (default: %(default)s)",
    )
    p.add_argument(
        "--address", default=None, help="existing Ray cluster (host:port or auto); default: start a local Ray"
    )
    p.add_argument(
        "--seed-bank", dest="seed", type=int, default=0, metavar="N", help="evaluation seed bank (default: 0)"
    )
    refuse_renamed(p, "--seed", "--seed-bank", "the evaluation seed bank N")
    p.add_argument("--config", default=None, help="YAML file of env config keys")
    add_assignments(
        p,
        "--env-set",
        dest="env_set",
        help="env config override, repeatable (e.g. --env-set vehicles_count=20)",
        what="env config overrides KEY=VALUE",
    )
    p.add_argument(
        "--policy-option",
        action="append",
        metavar="KEY=VALUE",
        help="policy option, repeatable (e.g. v0=28 for idm-mobil; planner.cost_budget=0.5 or "
        "planner.horizon=15 or rule.kp_lateral=1.0 for a checkpoint: planner and rule-expert settings "
        "may differ from training's; world_model.cost_unweight=false reads its cost head as trained, "
        "world_model.termination_cost=5 floors the cost by the continuation head)",
    )
    p.add_argument(
        "--safety-layer",
        choices=("off", "rule"),
        default=None,
        help="checkpoints only: 'rule' runs the opt-in rule safety layer around the planner's action "
        "(not the method; its records are labelled +rule-safety-layer), 'off' the method alone "
        "(default: as the checkpoint was trained; every preset trains without it)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace results already in --out")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted evaluation in --out (its finished episodes are kept)",
    )
    p.add_argument(
        "--record-trajectories",
        type=int,
        default=0,
        metavar="N",
        help="store every vehicle's pose per step for the first N episodes of each density in "
        "trajectories.parquet (about 0.1 MB per 200-step episode; `wmrmoe report replay` animates them) "
        "(default: 0)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_eval)


def prepare_eval(args: argparse.Namespace) -> dict[str, Any]:
    """Validate everything ``wmrmoe eval`` needs; no Ray, no envs built."""
    from wmrmoe_ray.cluster import check_address
    from wmrmoe_ray.envs.config import CMDPConfig
    from wmrmoe_ray.eval import policies
    from wmrmoe_ray.eval.outputs import check_out_dir
    from wmrmoe_ray.eval.seeds import MAX_BANK

    if args.episodes < 1:
        raise UsageError(f"--episodes {args.episodes}: give at least 1 episode per density.")
    if not 0 <= args.record_trajectories <= args.episodes:
        raise UsageError(
            f"--record-trajectories {args.record_trajectories}: give 0 to {args.episodes} "
            "(the episodes per density)."
        )
    if args.workers < 1:
        raise UsageError(f"--workers {args.workers}: give at least 1 worker.")
    if not 1 <= args.batch <= 256:
        raise UsageError(f"--batch {args.batch}: give 1 (episode by episode) to 256 episodes per group.")
    if not 0 <= args.seed <= MAX_BANK:
        raise UsageError(f"--seed-bank {args.seed}: evaluation seed banks are 0..{MAX_BANK}.")
    densities = [d.strip() for d in str(args.density).split(",") if d.strip()]
    if not densities:
        raise UsageError("--density is empty; use e.g. low,medium,high.")
    if len(set(densities)) != len(densities):
        raise UsageError(f"--density {args.density!r} names a density twice.")
    base = deep_merge(load_config_file(args.config), parse_assignments(args.env_set, "--env-set"))
    if "density" in base:
        raise UsageError("set the density with --density, not in --config/--env-set.")
    configs = []
    for d in densities:
        try:
            value: Any = float(d) if d not in ("low", "medium", "high") else d
        except ValueError:
            value = d
        configs.append(CMDPConfig.from_dict(base, density=value))
    try:
        spec = policies.resolve(args.policy)
        options = parse_assignments(args.policy_option, "--policy-option")
        if args.safety_layer is not None:
            if spec.name != "checkpoint":
                raise UsageError(
                    f"--safety-layer applies to trained checkpoints; --policy {args.policy!r} is not one "
                    "(drop --safety-layer)."
                )
            options = deep_merge(options, {"safety": {"layer": args.safety_layer}})
        if options:
            spec = type(spec)(name=spec.name, path=spec.path, options=options)
        spec.build(configs[0])  # a bad policy option or checkpoint fails here, not in a worker
    except (ValueError, OSError) as exc:
        raise UsageError(f"--policy {args.policy!r}: {exc}") from None
    out = check_out_dir(args.out, args.overwrite)
    identity = {
        "policy": {"name": spec.name, "path": spec.path, "options": spec.options},
        "env_configs": [c.to_dict() for c in configs],
        "episodes": args.episodes,
        "seed_bank": args.seed,
        "batch": args.batch if spec.batches else 1,
        "record_trajectories": args.record_trajectories,
    }
    partial, ident_file = out / PARTIAL_FILE, out / PARTIAL_IDENTITY
    if args.resume and args.overwrite:
        raise UsageError("--resume and --overwrite contradict each other; pick one.")
    if args.resume:
        if not partial.exists() or not ident_file.exists():
            raise UsageError(f"--resume: no interrupted evaluation in {out}; run without --resume.")
        if json.loads(ident_file.read_text()) != json.loads(json.dumps(identity)):
            raise UsageError(
                f"--resume: the policy, densities, episodes, seed bank or batch differ from those of the "
                f"evaluation interrupted in {out}; resume with the same arguments, or --overwrite."
            )
    elif partial.exists() and not args.overwrite:
        raise UsageError(
            f"--out {str(out)!r} holds an interrupted evaluation ({PARTIAL_FILE}); pass --resume to "
            "continue it, --overwrite to start again, or choose another directory."
        )
    check_address(args.address)
    return {"configs": configs, "policy": spec, "out": out, "identity": identity}


PARTIAL_FILE = "episodes.partial.jsonl"  # finished jobs' records, one JSON line per job, as they end
PARTIAL_IDENTITY = "episodes.partial.json"  # what the partial records are of (--resume compares it)


def cmd_eval(args: argparse.Namespace) -> int:
    from wmrmoe_ray.cluster import init_ray
    from wmrmoe_ray.eval.harness import make_tasks, run_tasks
    from wmrmoe_ray.eval.outputs import (
        append_partial_job,
        read_partial_jobs,
        write_json,
        write_parquet,
        write_text,
    )
    from wmrmoe_ray.eval.seeds import eval_seeds
    from wmrmoe_ray.report.summary import markdown_table, summarise

    plan = prepare_eval(args)
    configs, spec, out = plan["configs"], plan["policy"], plan["out"]
    started = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    partial = out / PARTIAL_FILE
    done = read_partial_jobs(partial) if args.resume else {}
    if done:
        print(f"resuming: {sum(len(r) for r in done.values())} finished episode(s) kept", file=sys.stderr)
    else:
        partial.write_text("")
        write_json(out / PARTIAL_IDENTITY, plan["identity"])

    # fault injection for the tests: behave as Ctrl-C after this many groups are written
    interrupt_after = int(os.environ.get("WMRMOE_FAULT_INTERRUPT_EVAL_AFTER", "0") or 0)
    written = [0]

    def keep(key: str, recs: list[dict[str, Any]]) -> None:
        append_partial_job(partial, key, recs)
        written[0] += 1
        if interrupt_after and written[0] >= interrupt_after:
            raise KeyboardInterrupt(f"WMRMOE_FAULT_INTERRUPT_EVAL_AFTER={interrupt_after}")

    ray = init_ray(args.address, num_cpus=max(args.workers, os.cpu_count() or 1))
    try:
        tasks = make_tasks(configs, args.episodes, args.seed, record_first=args.record_trajectories)
        records = run_tasks(
            spec, tasks, args.workers, progress=not args.no_progress, batch=args.batch, done=done, on_job=keep
        )
    finally:
        ray.shutdown()
    wall = time.perf_counter() - t0
    summary = summarise(records)
    seeds = eval_seeds(args.episodes, args.seed)
    meta = {
        "command": "wmrmoe eval",
        "argv": sys.argv,
        "started_at": started,
        "wall_s": wall,
        "policy": {"name": spec.name, "path": spec.path, "options": spec.options, "label": spec.label},
        "episodes_per_density": args.episodes,
        "workers": args.workers,
        "batch": args.batch if spec.batches else 1,
        "address": args.address,
        "seed_bank": args.seed,
        "seeds": [seeds[0], seeds[-1]],
        "simulator": sorted({c.simulator for c in configs}),
        "env_configs": {str(c.density): c.to_dict() for c in configs},
        "hosts": sorted({r["host"] for r in records}),
        "nodes": sorted({r["node_id"] for r in records}),
        "versions": versions(),
    }
    out.mkdir(parents=True, exist_ok=True)
    trajectories = [
        {
            "density_level": r["density_level"],
            "seed": r["seed"],
            "episode": r["episode"],
            **r.pop("trajectory"),
        }
        for r in records
        if "trajectory" in r
    ]
    if trajectories:
        write_parquet(out / "trajectories.parquet", trajectories)
        meta["trajectories"] = {
            "episodes": len(trajectories),
            "bytes": (out / "trajectories.parquet").stat().st_size,
        }
    write_parquet(out / "episodes.parquet", records)
    write_json(out / "summary.json", summary)
    table = markdown_table(summary, spec.label)
    write_text(out / "summary.md", table)
    write_json(out / "run.json", meta)
    partial.unlink()
    (out / PARTIAL_IDENTITY).unlink()
    print(table)
    print(f"wall time {wall:.1f} s, {len(records)} episodes on {args.workers} worker(s); results in {out}/")
    return 0
