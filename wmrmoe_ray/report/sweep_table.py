"""Sweep tables rebuilt from per-episode records: one row per cell x density.

Within a cell, each training seed's episodes are averaged first; the table reports the mean and
standard deviation *over seeds* (population std), as the paper does for its 5 seeds. A cell with a
single seed reports the standard deviation over its episodes instead (``std_over`` says which).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from wmrmoe_ray.report.summary import DENSITY_ORDER, METRICS

METRIC_NAMES = tuple(METRICS)


def aggregate_cells(records: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    groups: dict[tuple[str, str], dict[int, list[Mapping[str, Any]]]] = defaultdict(lambda: defaultdict(list))
    for r in records:
        groups[(str(r["cell"]), str(r["density_level"]))][int(r.get("train_seed", 0))].append(r)
    rows = []
    for (cell, density), by_seed in sorted(
        groups.items(), key=lambda kv: (kv[0][0], DENSITY_ORDER.get(kv[0][1], 9), kv[0][1])
    ):
        row: dict[str, Any] = {
            "cell": cell,
            "density": density,
            "n_seeds": len(by_seed),
            "episodes": sum(len(v) for v in by_seed.values()),
            "std_over": "seeds" if len(by_seed) > 1 else "episodes",
        }
        for name, (col, scale) in METRICS.items():
            per_seed = [np.mean([float(r[col]) for r in recs]) * scale for recs in by_seed.values()]
            if len(by_seed) > 1:
                row[f"{name}_mean"], row[f"{name}_std"] = float(np.mean(per_seed)), float(np.std(per_seed))
            else:
                values = np.array([float(r[col]) for r in next(iter(by_seed.values()))]) * scale
                row[f"{name}_mean"], row[f"{name}_std"] = float(values.mean()), float(values.std())
        rows.append(row)
    return rows


def _find(cells: list[dict[str, Any]], cell: str, density: str) -> dict[str, Any] | None:
    for row in cells:
        if row["cell"] == cell and row["density"] == density:
            return row
    return None


def check_criteria(spec: Any, cells: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    names = sorted({c["cell"] for c in cells})
    for crit in spec.criteria:
        for name in [crit.cell] if crit.cell else names:
            row = _find(cells, name, crit.density)
            value = None if row is None else row[f"{crit.metric}_mean"]
            out.append(
                {
                    "criterion": f"{crit.metric} {crit.op} {crit.value:g} at {crit.density}",
                    "cell": name,
                    "value": value,
                    "holds": None if value is None else bool(crit.holds(value)),
                }
            )
    return out


def best_and_front(spec: Any, cells: list[dict[str, Any]]) -> dict[str, Any]:
    """The objective's best feasible cell and the (AER up, AEC down) non-dominated front."""
    obj = spec.objective
    at = [c for c in cells if c["density"] == obj.density]
    con = obj.constraint
    feasible = [
        c
        for c in at
        if (r := _find(cells, c["cell"], con.density)) is not None and con.holds(r[f"{con.metric}_mean"])
    ]
    best = max(feasible, key=lambda c: c[f"{obj.metric}_mean"]) if feasible else None
    front = [
        c
        for c in at
        if not any(
            o["AER_mean"] >= c["AER_mean"]
            and o["AEC_mean"] <= c["AEC_mean"]
            and (o["AER_mean"] > c["AER_mean"] or o["AEC_mean"] < c["AEC_mean"])
            for o in at
        )
    ]
    front.sort(key=lambda c: c["AEC_mean"])
    return {
        "objective": f"max {obj.metric} at {obj.density} s.t. {con.metric} {con.op} {con.value:g} "
        f"at {con.density}",
        "best_cell": None if best is None else best["cell"],
        "best": best,
        "front": [
            {"cell": c["cell"], "AER": c["AER_mean"], "AEC": c["AEC_mean"], "SR": c["SR_mean"]} for c in front
        ],
    }


def _pm(row: dict[str, Any] | None, name: str) -> str:
    if row is None:
        return "—"
    return f"{row[f'{name}_mean']:.1f} ± {row[f'{name}_std']:.1f}"


def sweep_markdown(
    spec: Any, cells: list[dict[str, Any]], criteria: list[dict[str, Any]], best: dict[str, Any] | None
) -> str:
    densities = sorted({c["density"] for c in cells}, key=lambda d: (DENSITY_ORDER.get(d, 9), d))
    names = sorted({c["cell"] for c in cells})
    lines = [
        f"# Sweep `{spec.name}`",
        "",
        spec.description.strip(),
        "",
        f"Success criteria: {spec.success.strip()}",
        "",
    ]
    head = "| Cell | " + " | ".join(f"{d} SR (%) | {d} AER | {d} AEC" for d in densities) + " |"
    lines += [head, "|---|" + "---|" * (3 * len(densities))]
    for name in names:
        cols = []
        for d in densities:
            row = _find(cells, name, d)
            cols += [_pm(row, "SR"), _pm(row, "AER"), _pm(row, "AEC")]
        lines.append(f"| {name} | " + " | ".join(cols) + " |")
    lines += [
        "",
        "| Cell | Density | seeds | episodes | SR (%) | AER | AEC | AS (m/s) | ATD (m) | std over |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in cells:
        lines.append(
            f"| {c['cell']} | {c['density']} | {c['n_seeds']} | {c['episodes']} | "
            + " | ".join(_pm(c, m) for m in ("SR", "AER", "AEC", "AS", "ATD"))
            + f" | {c['std_over']} |"
        )
    if criteria:
        lines += ["", "| Criterion | Cell | Value | Holds |", "|---|---|---|---|"]
        for c in criteria:
            value = "—" if c["value"] is None else f"{c['value']:.2f}"
            holds = {True: "yes", False: "no", None: "not measured (cell or density not in this run)"}
            lines.append(f"| {c['criterion']} | {c['cell']} | {value} | {holds[c['holds']]} |")
    if best is not None:
        lines += [
            "",
            f"Objective: {best['objective']}; best cell: **{best['best_cell']}**",
            "",
            "| Front (AER up, AEC down) | AER | AEC | SR (%) |",
            "|---|---|---|---|",
        ]
        for f in best["front"]:
            lines.append(f"| {f['cell']} | {f['AER']:.1f} | {f['AEC']:.2f} | {f['SR']:.1f} |")
    return "\n".join(lines) + "\n"
