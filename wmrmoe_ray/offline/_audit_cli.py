"""The command line the checkpoint audits share (``crash_audit``, ``shield_audit``)."""

from __future__ import annotations

import argparse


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
