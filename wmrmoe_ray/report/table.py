"""``wmrmoe report table RESULT_DIR...``: one table of saved evaluation summaries (no Ray).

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


def results_table(dirs: Sequence[Path]) -> str:
    """The paper's density table (SR, AER, AEC as mean ± std per density) of ``dirs``, in order."""
    rows = []
    for d in dirs:
        summary, run = read_result(Path(d))
        rows.append((row_label(run), summary))
    return paper_table(rows) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="wmrmoe report table", description=__doc__.splitlines()[0])
    p.add_argument("dirs", nargs="+", help="evaluation directories (summary.json + run.json)")
    a = p.parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        print(results_table([Path(d) for d in a.dirs]), end="")
    except TableError as exc:
        print(f"wmrmoe report table: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
