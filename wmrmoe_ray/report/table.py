"""``wmrmoe report table DIR...``: one table of saved evaluation summaries (no Ray).

A ``DIR`` is an evaluation directory or a sweep directory (``wmrmoe tune --out``): a sweep gives one
row per cell (e.g. ``algo=sac``), each metric as the mean ± std over the cell's training seeds
(over episodes where the cell has one seed), from the sweep's per-cell table ``results.parquet``.

Each directory holds what ``wmrmoe eval`` wrote: ``summary.json`` (per density AER, AEC, SR, AS,
ATD as mean and std over episodes) and ``run.json`` (the policy, the episodes per density, the
seed bank, versions), and optionally ``result.json`` (``label``: the row's name, ``how``: the
commands that made it). The README's headline table is this command's output over the directories
under ``results/`` that its marker names; ``tests/test_readme_table.py`` checks that they agree.

A ``DIR`` may also be several evaluation directories joined by ``+`` (``results/a+results/b``), one
per training seed of the same policy on the same episodes: one row, each metric as the mean ± std
(population, as the sweep tables) over the directories' per-seed means. So a table over seeds can
be built from runs made and saved one at a time, in different sittings. The row's name is the
first directory's ``result.json`` ``group`` (or its label).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from wmrmoe_ray.report.summary import paper_table


class TableError(ValueError):
    """A result directory that cannot be read; the message names it."""


def read_result(path: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(summary, run)`` of an evaluation directory; ``run["result"]`` holds its ``result.json``."""
    try:
        summary = json.loads((path / "summary.json").read_text())
        run = json.loads((path / "run.json").read_text())
        if (path / "result.json").exists():  # optional: {"label": ..., "how": ...} for the table
            run = {**run, "result": json.loads((path / "result.json").read_text())}
    except FileNotFoundError as exc:
        raise TableError(
            f"{path}: no {Path(exc.filename).name}; give directories `wmrmoe eval --out` wrote"
        ) from None
    except ValueError as exc:
        raise TableError(f"{path}: not valid JSON ({exc})") from None
    return summary, run


def policy_label(run: dict[str, Any]) -> str:
    """The row's name: ``result.json``'s label, else the evaluated policy's."""
    return run.get("result", {}).get("label") or run.get("policy", {}).get("label") or "?"


def row_label(run: dict[str, Any]) -> str:
    """The policy's label, its episodes per density and its seed bank: ``IDM-MOBIL (100 eps, bank 0)``."""
    eps, bank = run.get("episodes_per_density", "?"), run.get("seed_bank", "?")
    return f"{policy_label(run)} ({eps} eps, bank {bank})"


def is_sweep(path: Path) -> bool:
    return (path / "sweep.json").is_file()


def read_sweep(path: Path) -> list[tuple[str, dict[str, Any]]]:
    """One ``(label, summary)`` per cell of a sweep directory: per density, SR, AER and AEC as the
    mean and std over the cell's training seeds."""
    from wmrmoe_ray.eval.outputs import read_parquet_records

    try:
        name = json.loads((path / "sweep.json").read_text())["spec"]["name"]
        rows = read_parquet_records(path / "results.parquet")
    except (FileNotFoundError, OSError) as exc:
        raise TableError(f"{path}: the sweep has no results yet ({exc}); let `wmrmoe tune` finish") from None
    except (ValueError, KeyError) as exc:
        raise TableError(f"{path}: not a readable sweep directory ({exc})") from None
    cells: dict[str, dict[str, Any]] = {}
    seeds: dict[str, tuple[int, int, str]] = {}
    for r in rows:
        cells.setdefault(r["cell"], {})[r["density"]] = {
            m: {"mean": float(r[f"{m}_mean"]), "std": float(r[f"{m}_std"])} for m in ("SR", "AER", "AEC")
        }
        seeds[r["cell"]] = (int(r["n_seeds"]), int(r["episodes"]), str(r["std_over"]))
    out = []
    for cell, summary in cells.items():
        n, eps, over = seeds[cell]
        plural = "s" if n != 1 else ""
        out.append(
            (f"{name}: {cell} ({n} seed{plural}, {eps // max(n, 1)} eps each, ± over {over})", summary)
        )
    return out


def read_group(paths: Sequence[Path]) -> tuple[str, dict[str, Any]]:
    """One ``(label, summary)`` over evaluation directories of one policy on several training seeds:
    per density (those all of them hold), SR, AER and AEC as the mean and population std over the
    directories' means. They must share the episodes per density and the seed bank."""
    results = [read_result(p) for p in paths]
    keys = {(run.get("episodes_per_density"), run.get("seed_bank")) for _, run in results}
    if len(keys) != 1:
        raise TableError(
            f"{'+'.join(map(str, paths))}: a group's directories must share the episodes per density "
            f"and the seed bank (they have {sorted(keys, key=str)}); evaluate every seed alike"
        )
    groups = {run.get("result", {}).get("group") for _, run in results}
    if len(groups) > 1:
        raise TableError(
            f"{'+'.join(map(str, paths))}: the directories' result.json name different groups "
            f"({sorted(map(str, groups))}); join only one policy's seeds"
        )
    levels = [lv for lv in results[0][0] if all(lv in s for s, _ in results)]
    summary: dict[str, Any] = {lv: {} for lv in levels}
    for lv in levels:
        for m in ("SR", "AER", "AEC"):
            per_seed = [s[lv][m]["mean"] for s, _ in results]
            summary[lv][m] = {"mean": float(np.mean(per_seed)), "std": float(np.std(per_seed))}
    first = results[0][1]
    name = first.get("result", {}).get("group") or policy_label(first)
    eps, bank = keys.pop()
    return f"{name} ({len(paths)} seeds, {eps} eps each, bank {bank}, ± over seeds)", summary


def results_table(dirs: Sequence[Path]) -> str:
    """The paper's density table (SR, AER, AEC as mean ± std per density) of ``dirs``, in order."""
    rows = []
    for d in dirs:
        if not Path(d).exists() and "+" in str(d):
            rows.append(read_group([Path(p) for p in str(d).split("+")]))
        elif is_sweep(Path(d)):
            rows += read_sweep(Path(d))
        else:
            summary, run = read_result(Path(d))
            rows.append((row_label(run), summary))
    return paper_table(rows) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="wmrmoe report table", description=__doc__.splitlines()[0])
    p.add_argument(
        "dirs",
        nargs="+",
        help="evaluation directories (summary.json + run.json), sweep directories (wmrmoe tune --out), or "
        "evaluation directories of one policy's training seeds joined by + (one row over the seeds)",
    )
    a = p.parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        print(results_table([Path(d) for d in a.dirs]), end="")
    except TableError as exc:
        print(f"wmrmoe report table: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
