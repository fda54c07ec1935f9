"""The command line the checkpoint audits share (``crash_audit``, ``shield_audit``)."""

from __future__ import annotations

import argparse
from typing import Any


def audit_parser(prog: str, doc: str, episodes: int, seed_bank: int) -> argparse.ArgumentParser:
    """``--policy``, ``--density``, ``--episodes``, ``--seed-bank`` and ``--json``."""
    p = argparse.ArgumentParser(prog=prog, description=doc.splitlines()[0])
    p.add_argument("--policy", required=True, help="a `wmrmoe train` run directory or checkpoint")
    p.add_argument("--density", default="medium")
    p.add_argument("--episodes", type=int, default=episodes)
    p.add_argument("--seed-bank", type=int, default=seed_bank)
    p.add_argument("--json", help="write the full report here")
    return p


def check_audit_args(p: argparse.ArgumentParser, a: argparse.Namespace) -> None:
    """Usage errors (exit 2) before any episode runs: episode count, the checkpoint's presence."""
    if a.episodes < 1:
        p.error("--episodes must be >= 1")
    from wmrmoe_ray.eval.checkpoint_policy import _is_checkpoint

    if not _is_checkpoint(a.policy):
        p.error(
            f"--policy {a.policy}: no wmrmoe_policy.pt there or in its checkpoint/; "
            "give a `wmrmoe train --out` directory."
        )


def add_policy_option(p: argparse.ArgumentParser, example: str) -> None:
    """A repeatable ``--policy-option SECTION.KEY=VALUE``, as ``wmrmoe eval`` takes."""
    p.add_argument(
        "--policy-option",
        action="append",
        metavar="SECTION.KEY=VALUE",
        help=f"override a setting of the checkpoint's method config, as `wmrmoe eval` does (e.g. {example})",
    )


def policy_options(p: argparse.ArgumentParser, a: argparse.Namespace, example: str) -> dict[str, Any]:
    """``--policy-option`` as the checkpoint policy's options, validated by building the policy
    once: a malformed, unknown or out-of-range one is a usage error (exit 2) before any episode."""
    from wmrmoe_ray.cli.common import UsageError, parse_assignments
    from wmrmoe_ray.envs.config import CMDPConfig
    from wmrmoe_ray.eval.checkpoint_policy import CheckpointPolicy

    try:
        options = parse_assignments(a.policy_option, "--policy-option", example)
        if options:
            CheckpointPolicy(a.policy, CMDPConfig(), dict(options))
    except (UsageError, ValueError, TypeError) as exc:  # ConfigError is a ValueError
        p.error(str(exc))
    return options
