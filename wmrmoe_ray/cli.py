"""The ``wmrmoe`` command.

Every subcommand validates all of its input (config keys and ranges, policy names, output
directories, cluster addresses) before Ray starts, and never overwrites earlier results without
``--overwrite``.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from wmrmoe_ray.cluster import ClusterError
from wmrmoe_ray.core.strict_config import ConfigError, deep_merge
from wmrmoe_ray.eval.harness import DEFAULT_BATCH as DEFAULT_EVAL_BATCH
from wmrmoe_ray.eval.outputs import OutputExistsError


class UsageError(ValueError):
    """Bad command-line input; the message says how to fix it."""


# -- shared parsing helpers -------------------------------------------------------------------
def parse_assignments(
    items: Sequence[str] | None, what: str, example: str = "vehicles_count=20"
) -> dict[str, Any]:
    """``["a=1", "reward.w_c=0.5"]`` -> nested dict with YAML-typed values."""
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise UsageError(f"{what} {item!r} must look like KEY=VALUE (e.g. {example}).")
        try:
            value = yaml.safe_load(raw) if raw != "" else ""
        except yaml.YAMLError as exc:
            raise UsageError(f"{what} {item!r}: cannot parse the value ({exc}).") from None
        node = out
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise UsageError(f"{what} {item!r} conflicts with an earlier assignment.")
        node[parts[-1]] = value
    return out


def load_config_file(
    path: str | None, flag: str = "--config", what: str = "env config keys"
) -> dict[str, Any]:
    """The mapping in the YAML file ``path`` (``{}`` for none); errors name ``flag``."""
    if not path:
        return {}
    if not os.path.exists(path):
        raise UsageError(f"{flag} {path!r} does not exist.")
    try:
        with open(path) as fh:
            data = yaml.safe_load(fh) or {}
    except yaml.YAMLError as exc:
        raise UsageError(f"{flag} {path!r} is not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise UsageError(f"{flag} {path!r} must hold a mapping of {what}.")
    return data


def versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version()}
    for pkg in ("wmrmoe_ray", "ray", "torch", "highway-env", "gymnasium", "numpy"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "not installed"
    return out


# -- wmrmoe eval ------------------------------------------------------------------------------
def _eval_parser(sub: argparse._SubParsersAction) -> None:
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
    p.add_argument("--seed", type=int, default=0, help="evaluation seed bank (default: 0)")
    p.add_argument("--config", default=None, help="YAML file of env config keys")
    p.add_argument(
        "--set",
        dest="env_set",
        action="append",
        metavar="KEY=VALUE",
        help="env config override, repeatable (e.g. --set vehicles_count=20)",
    )
    p.add_argument(
        "--policy-option",
        action="append",
        metavar="KEY=VALUE",
        help="policy option, repeatable (e.g. v0=28 for idm-mobil; planner.cost_budget=0.5 or "
        "planner.horizon=15 or rule.kp_lateral=1.0 for a checkpoint: planner and rule-expert settings "
        "may differ from training's)",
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
    if args.workers < 1:
        raise UsageError(f"--workers {args.workers}: give at least 1 worker.")
    if not 1 <= args.batch <= 256:
        raise UsageError(f"--batch {args.batch}: give 1 (episode by episode) to 256 episodes per group.")
    if not 0 <= args.seed <= MAX_BANK:
        raise UsageError(f"--seed {args.seed}: evaluation seed banks are 0..{MAX_BANK}.")
    densities = [d.strip() for d in str(args.density).split(",") if d.strip()]
    if not densities:
        raise UsageError("--density is empty; use e.g. low,medium,high.")
    if len(set(densities)) != len(densities):
        raise UsageError(f"--density {args.density!r} names a density twice.")
    base = deep_merge(load_config_file(args.config), parse_assignments(args.env_set, "--set"))
    if "density" in base:
        raise UsageError("set the density with --density, not in --config/--set.")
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


def _read_partial(path: Path) -> dict[str, list[dict[str, Any]]]:
    """Job key -> records of an interrupted evaluation; a torn last line (a crash mid-write) is
    dropped, so that job runs again."""
    done: dict[str, list[dict[str, Any]]] = {}
    for line in path.read_text().splitlines():
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            continue
        done[entry["job"]] = entry["records"]
    return done


def _json_value(value: Any) -> Any:
    return value.item() if hasattr(value, "item") else str(value)


def cmd_eval(args: argparse.Namespace) -> int:
    from wmrmoe_ray.cluster import init_ray
    from wmrmoe_ray.eval.harness import make_tasks, run_tasks
    from wmrmoe_ray.eval.outputs import write_json, write_parquet, write_text
    from wmrmoe_ray.eval.seeds import eval_seeds
    from wmrmoe_ray.report.summary import markdown_table, summarise

    plan = prepare_eval(args)
    configs, spec, out = plan["configs"], plan["policy"], plan["out"]
    started = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    partial = out / PARTIAL_FILE
    done = _read_partial(partial) if args.resume else {}
    if done:
        print(f"resuming: {sum(len(r) for r in done.values())} finished episode(s) kept", file=sys.stderr)
    else:
        partial.write_text("")
        write_json(out / PARTIAL_IDENTITY, plan["identity"])

    # fault injection for the tests: behave as Ctrl-C after this many groups are written
    interrupt_after = int(os.environ.get("WMRMOE_FAULT_INTERRUPT_EVAL_AFTER", "0") or 0)
    written = [0]

    def keep(key: str, recs: list[dict[str, Any]]) -> None:
        with partial.open("a") as f:
            f.write(json.dumps({"job": key, "records": recs}, default=_json_value) + "\n")
            f.flush()
            os.fsync(f.fileno())
        written[0] += 1
        if interrupt_after and written[0] >= interrupt_after:
            raise KeyboardInterrupt(f"WMRMOE_FAULT_INTERRUPT_EVAL_AFTER={interrupt_after}")

    ray = init_ray(args.address, num_cpus=max(args.workers, os.cpu_count() or 1))
    try:
        tasks = make_tasks(configs, args.episodes, args.seed)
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


# -- commands implemented in their own modules ----------------------------------------------
DELEGATED = {
    # "wmrmoe <name> ARGS..." -> <module>.main(ARGS) -> exit code; each parses its own arguments
    "bench env": ("wmrmoe_ray.bench.env", "steps/s of the stock and fast simulators"),
    "bench planner": ("wmrmoe_ray.bench.planner", "planning latency and achieved FLOP/s"),
    "bench train": ("wmrmoe_ray.bench.train", "sampling, learner and memory figures of training"),
    "wm-check": ("wmrmoe_ray.offline.wm_check", "offline world-model prediction check"),
    "report curves": ("wmrmoe_ray.report.curves:curves_main", "learning curves of a training run"),
    "report compare": ("wmrmoe_ray.report.curves:compare_main", "one table of several evaluations"),
}


def _entry(spec: str) -> Any:
    """``"package.module"`` -> its ``main``; ``"package.module:func"`` -> ``func``."""
    import importlib

    module, _, func = spec.partition(":")
    return getattr(importlib.import_module(module), func or "main")


def _delegate(args: argparse.Namespace) -> int:
    return int(_entry(args.delegate_module)(args.rest) or 0)


def _delegated_parsers(sub: argparse._SubParsersAction) -> None:
    groups: dict[str, argparse._SubParsersAction] = {}
    for name, (module, help_text) in DELEGATED.items():
        words = name.split()
        target = sub
        if len(words) == 2:
            if words[0] not in groups:
                group = sub.add_parser(words[0], help=f"{words[0]} commands")
                groups[words[0]] = group.add_subparsers(dest="subcommand", required=True)
            target = groups[words[0]]
        p = target.add_parser(words[-1], help=help_text, add_help=False)
        p.add_argument("rest", nargs=argparse.REMAINDER)
        p.set_defaults(func=_delegate, delegate_module=module)


# -- entry point ------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="wmrmoe", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    _eval_parser(sub)
    from wmrmoe_ray.training import add_parser as _train_parser

    _train_parser(sub)
    from wmrmoe_ray.tune.command import add_parser as _tune_parser

    _tune_parser(sub)
    _delegated_parsers(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    for name, (module, _) in DELEGATED.items():
        words = name.split()
        if argv[: len(words)] == words:
            # the module parses its own arguments (argparse.REMAINDER would drop leading options)
            return int(_entry(module)(argv[len(words) :]) or 0)
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (UsageError, ConfigError, ClusterError, OutputExistsError) as exc:
        print(f"wmrmoe {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        if args.command == "eval" and (Path(args.out) / PARTIAL_FILE).exists():
            print(
                f"wmrmoe eval: interrupted; the finished episodes are kept in {args.out}/{PARTIAL_FILE} "
                "(continue with the same arguments and --resume).",
                file=sys.stderr,
            )
        else:
            print(f"wmrmoe {args.command}: interrupted; nothing was written.", file=sys.stderr)
        return 130


if __name__ == "__main__":
    # run the importable module, so that its exception classes are the ones other modules raise
    from wmrmoe_ray.cli import main as _main

    sys.exit(_main())
