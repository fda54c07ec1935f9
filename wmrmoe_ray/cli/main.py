"""The ``wmrmoe`` command: the entry point, which parses the verb and hands over to its module.

Every subcommand validates all of its input (config keys and ranges, policy names, output
directories, cluster addresses) before Ray starts, and never overwrites earlier results without
``--overwrite``. Command modules import their shared helpers from :mod:`wmrmoe_ray.cli.common`,
never this module.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from wmrmoe_ray.cli.common import UsageError
from wmrmoe_ray.cli.eval import PARTIAL_FILE
from wmrmoe_ray.cli.eval import add_parser as _eval_parser
from wmrmoe_ray.cluster import ClusterError
from wmrmoe_ray.core.strict_config import ConfigError
from wmrmoe_ray.eval.outputs import OutputExistsError

# -- commands implemented in their own modules ----------------------------------------------
DELEGATED = {
    # "wmrmoe <name> ARGS..." -> <module>.main(ARGS) -> exit code; each parses its own arguments
    "bench env": ("wmrmoe_ray.bench.env", "steps/s of the stock and fast simulators"),
    "bench planner": ("wmrmoe_ray.bench.planner", "planning latency and achieved FLOP/s"),
    "bench train": ("wmrmoe_ray.bench.train", "sampling, learner and memory figures of training"),
    "bench scaling": (
        "wmrmoe_ray.bench.scaling",
        "per-part costs of training and a model of steps/s at scale",
    ),
    "bench soak": ("wmrmoe_ray.bench.soak", "memory of the driver and runners over a long training run"),
    "bench reference": (
        "wmrmoe_ray.bench.reference",
        "a baseline's learner on a standard gymnasium task (SAC on Pendulum-v1)",
    ),
    "wm-check": ("wmrmoe_ray.offline.wm_check", "offline world-model prediction check"),
    "wm-finetune": (
        "wmrmoe_ray.offline.wm_finetune",
        "more world-model updates on a checkpoint's own replay (judge them with wm-check --model)",
    ),
    "report curves": ("wmrmoe_ray.report.curves:curves_main", "learning curves of a training run"),
    "report table": ("wmrmoe_ray.report.table", "one table of saved evaluation summaries (results/)"),
    "report replay": ("wmrmoe_ray.report.replay", "an evaluated episode as an animated bird's-eye GIF"),
    "report html": ("wmrmoe_ray.report.html", "one static page of results from saved records"),
    "report compare": ("wmrmoe_ray.report.curves:compare_main", "one table of several evaluations"),
    "report front": ("wmrmoe_ray.report.front", "the AER against AEC front of a sweep's search"),
    "report plans": (
        "wmrmoe_ray.report.plans",
        "the mechanism figures (modes, routing within an episode, rollout fidelity) from recorded decisions",
    ),
    "record plans": (
        "wmrmoe_ray.offline.record_plans",
        "a checkpoint's decisions in full (candidates, elites, GMM, CEM shadow, open-loop predictions)",
    ),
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
        elif args.command == "tune":
            print(
                "wmrmoe tune: interrupted; the finished trials and evaluation groups are kept under --out "
                "(continue with the same arguments and --resume).",
                file=sys.stderr,
            )
        else:
            print(f"wmrmoe {args.command}: interrupted; nothing was written.", file=sys.stderr)
        return 130


if __name__ == "__main__":
    # run the importable module, so that its exception classes are the ones other modules raise
    from wmrmoe_ray.cli.main import main as _main

    sys.exit(_main())
