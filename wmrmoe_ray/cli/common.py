"""What every ``wmrmoe`` command shares: the usage error, ``KEY=VALUE`` assignments, the refusal
of renamed flags, YAML config files and the versions recorded with results. Imports nothing of the
commands."""

from __future__ import annotations

import argparse
import os
import platform
from collections.abc import Sequence
from typing import Any

import yaml


class UsageError(ValueError):
    """Bad command-line input; the message says how to fix it."""


# -- shared parsing helpers -------------------------------------------------------------------
class RenamedFlag(argparse.Action):
    """An old spelling of a renamed option: refused while parsing (exit 2, before any work) with a
    message naming the new flag. Hidden from ``--help``; sets nothing on the namespace."""

    def __init__(self, option_strings: Sequence[str], dest: str, *, new: str, what: str, **kwargs: Any):
        self.new, self.what = new, what
        kwargs.setdefault("nargs", "?")  # `--set K=V` and `--set=K=V` both reach the refusal
        super().__init__(option_strings, dest, **kwargs)

    def __call__(
        self, parser: argparse.ArgumentParser, namespace: Any, values: Any, option_string: Any = None
    ) -> None:
        parser.error(f"{option_string} is now {self.new} ({self.what})")


def refuse_renamed(parser: argparse.ArgumentParser | Any, old: str, new: str, what: str) -> None:
    """Register ``old`` on ``parser`` (or an argument group) as a refused spelling of ``new``, e.g.
    ``refuse_renamed(p, "--set", "--env-set", "env config overrides KEY=VALUE")``: ``--set`` then
    exits 2 with ``... error: --set is now --env-set (env config overrides KEY=VALUE)``."""
    parser.add_argument(
        old,
        action=RenamedFlag,
        new=new,
        what=what,
        dest=argparse.SUPPRESS,
        default=argparse.SUPPRESS,
        help=argparse.SUPPRESS,
    )


def add_assignments(
    parser: argparse.ArgumentParser | Any, flag: str, *, dest: str, help: str, what: str, old: str = "--set"
) -> None:
    """A repeatable ``flag KEY=VALUE`` option (read with :func:`parse_assignments`), with ``old``
    refused as its former spelling (:func:`refuse_renamed`)."""
    parser.add_argument(flag, dest=dest, action="append", metavar="KEY=VALUE", help=help)
    refuse_renamed(parser, old, flag, what)


def parse_assignments(
    items: Sequence[str] | None,
    what: str,
    example: str = "vehicles_count=20",
    flat_under: Sequence[str] = (),
) -> dict[str, Any]:
    """``["a=1", "reward.w_c=0.5"]`` -> nested dict with YAML-typed values.

    Under a top-level key in ``flat_under`` the rest of the key stays one dotted key:
    ``grid.planner.horizon=[5,10]`` -> ``{"grid": {"planner.horizon": [5, 10]}}``.
    """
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
        if len(parts) > 2 and parts[0] in flat_under:
            parts = [parts[0], ".".join(parts[1:])]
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
