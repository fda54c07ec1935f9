"""``wmrmoe report table DIR...``: one table of saved evaluation summaries (no Ray).

A ``DIR`` is an evaluation directory or a sweep directory (``wmrmoe tune --out``): a sweep gives one
row per cell (e.g. ``algo=sac``), each metric as the mean ± std over the cell's training seeds
(over episodes where the cell has one seed), from the sweep's per-cell table ``results.parquet``.

Each directory holds what ``wmrmoe eval`` wrote: ``summary.json`` (per density AER, AEC, SR, AS,
ATD as mean and std over episodes) and ``run.json`` (the policy, the episodes per density, the
seed bank, versions), and optionally ``result.json`` (``label``: the row's name, ``how``: the
commands that made it). The README's headline table is this command's output over the directories
under ``results/`` that its marker names; ``tests/test_readme_table.py`` checks that they agree.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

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


def row_label(run: dict[str, Any]) -> str:
    """The policy's label, its episodes per density and its seed bank: ``IDM-MOBIL (100 eps, bank 0)``."""
    label = run.get("result", {}).get("label") or run.get("policy", {}).get("label") or "?"
    return f"{label} ({run.get('episodes_per_density', '?')} eps, bank {run.get('seed_bank', '?')})"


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


def results_table(dirs: Sequence[Path]) -> str:
    """The paper's density table (SR, AER, AEC as mean ± std per density) of ``dirs``, in order."""
    rows = []
    for d in dirs:
        if is_sweep(Path(d)):
            rows += read_sweep(Path(d))
            continue
        summary, run = read_result(Path(d))
        rows.append((row_label(run), summary))
    return paper_table(rows) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="wmrmoe report table", description=__doc__.splitlines()[0])
    p.add_argument(
        "dirs",
        nargs="+",
        help="evaluation directories (summary.json + run.json) or sweep directories (wmrmoe tune --out)",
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
