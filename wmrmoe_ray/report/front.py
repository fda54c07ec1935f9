"""``wmrmoe report front SWEEP_DIR [--plot FILE] [--out FILE]``: the safety/efficiency front of a sweep.

Rebuilt from the sweep's saved outputs alone (``results.parquet``, one row per cell and density,
mean and std over the seeds; ``sweep.json``, the objective and its best cell): each cell's AER
against its AEC at the objective's density, with the std over seeds as error bars, the cell's
value and SR beside its point, the non-dominated cells (AER up, AEC down) joined and the best
feasible cell ringed. The markdown is the same cells as a table, sorted by the searched value.
No Ray.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from wmrmoe_ray.eval.outputs import read_parquet_records, write_text


def load_front(sweep: Path) -> dict[str, Any]:
    """The objective's density, its rows, the front's cells and the best cell of a finished sweep;
    raises ValueError naming what is missing."""
    meta_file, results = sweep / "sweep.json", sweep / "results.parquet"
    for f in (meta_file, results):
        if not f.is_file():
            raise ValueError(f"{f} does not exist: give the --out directory of a finished `wmrmoe tune` run.")
    meta = json.loads(meta_file.read_text())
    best = meta.get("best")
    if not best:
        raise ValueError(f"{sweep}: the sweep has no objective (a search with `objective:` has a front).")
    density = meta["spec"]["objective"]["density"]
    rows = [r for r in read_parquet_records(results) if r["density"] == density]
    rows.sort(key=lambda r: _value(r["cell"]))
    return {
        "name": meta["spec"]["name"],
        "density": density,
        "objective": best["objective"],
        "rows": rows,
        "front": [f["cell"] for f in best["front"]],
        "best": best.get("best_cell"),
    }


def _value(cell: str) -> Any:
    """A searched cell's value (``planner.cost_budget=0.7148`` -> 0.7148) for sorting."""
    try:
        return (0, float(cell.rsplit("=", 1)[-1]))
    except ValueError:
        return (1, cell)


def front_markdown(front: dict[str, Any]) -> str:
    lines = [
        f"# Front of sweep `{front['name']}` at {front['density']} density",
        "",
        f"Objective: {front['objective']}; best cell: **{front['best'] or 'none meets the constraint'}**",
        "",
        "| cell | seeds | episodes | SR (%) | AER | AEC | AS (m/s) | on the front |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in front["rows"]:
        pm = [f"{r[f'{m}_mean']:.1f} ± {r[f'{m}_std']:.1f}" for m in ("SR", "AER", "AEC", "AS")]
        mark = "best" if r["cell"] == front["best"] else ("yes" if r["cell"] in front["front"] else "")
        lines.append(f"| {r['cell']} | {r['n_seeds']} | {r['episodes']} | " + " | ".join(pm) + f" | {mark} |")
    return "\n".join(lines) + "\n"


def plot_front(front: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.6))
    rows = front["rows"]
    ax.errorbar(
        [r["AEC_mean"] for r in rows],
        [r["AER_mean"] for r in rows],
        xerr=[r["AEC_std"] for r in rows],
        yerr=[r["AER_std"] for r in rows],
        fmt="o",
        color="tab:blue",
        ecolor="0.7",
        capsize=2,
    )
    on = sorted((r for r in rows if r["cell"] in front["front"]), key=lambda r: r["AEC_mean"])
    ax.plot([r["AEC_mean"] for r in on], [r["AER_mean"] for r in on], "-", color="tab:blue", alpha=0.5)
    for r in rows:
        text = f"{r['cell'].rsplit('=', 1)[-1]}\nSR {r['SR_mean']:.0f}%"
        at = (r["AEC_mean"], r["AER_mean"])
        ax.annotate(text, at, textcoords="offset points", xytext=(5, 4), fontsize=7)
        if r["cell"] == front["best"]:
            ax.plot(r["AEC_mean"], r["AER_mean"], "o", ms=14, mfc="none", mec="tab:red")
    ax.set_xlabel(f"AEC at {front['density']} density (mean ± std over seeds)")
    ax.set_ylabel("AER")
    ax.set_title(f"{front['name']}: best {front['best'] or 'none under the constraint'}", fontsize=9)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="wmrmoe report front", description=__doc__.split("\n\n")[1])
    p.add_argument("sweep", help="the --out directory of a finished `wmrmoe tune` search")
    p.add_argument("--plot", default=None, help="write the figure (PNG) here")
    p.add_argument("--out", default=None, help="write the markdown table here (default: print it)")
    args = p.parse_args(argv)
    try:
        front = load_front(Path(args.sweep))
    except ValueError as exc:
        print(f"wmrmoe report front: error: {exc}", file=sys.stderr)
        return 2
    text = front_markdown(front)
    if args.out:
        write_text(Path(args.out), text)
    else:
        print(text, end="")
    if args.plot:
        plot_front(front, Path(args.plot))
    return 0
