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


def paired_against(records: Iterable[Mapping[str, Any]], reference: str) -> list[dict[str, Any]]:
    """Each other cell minus ``reference``, per density, paired by training seed and episode seed
    (the same model seed on the same traffic): per training seed the mean and standard error over
    its episodes of the AER difference and the SR difference (points), and over the seeds both
    cells ran, the mean of the per-seed means with their std over seeds."""
    by: dict[tuple[str, str, int], dict[int, Mapping[str, Any]]] = defaultdict(dict)
    for r in records:
        by[(str(r["cell"]), str(r["density_level"]), int(r.get("train_seed", 0)))][int(r["seed"])] = r
    out = []
    for cell, density in sorted({(c, d) for c, d, _ in by if c != reference}):
        per_seed = []
        for (c, d, seed), eps in sorted(by.items()):
            ref = by.get((reference, d, seed))
            if c != cell or d != density or not ref:
                continue
            common = sorted(set(eps) & set(ref))
            if not common:
                continue
            aer = np.array([float(eps[k]["return"]) - float(ref[k]["return"]) for k in common])
            sr = np.array([float(eps[k]["success"]) - float(ref[k]["success"]) for k in common]) * 100.0
            se = float(aer.std(ddof=1) / np.sqrt(len(aer))) if len(aer) > 1 else float("nan")
            per_seed.append(
                {
                    "seed": seed,
                    "episodes": len(common),
                    "AER": float(aer.mean()),
                    "AER_se": se,
                    "SR": float(sr.mean()),
                }
            )
        if per_seed:
            a, b = np.array([x["AER"] for x in per_seed]), np.array([x["SR"] for x in per_seed])
            out.append(
                {
                    "cell": cell,
                    "density": density,
                    "reference": reference,
                    "per_seed": per_seed,
                    "AER_mean": float(a.mean()),
                    "AER_std": float(a.std()),
                    "SR_mean": float(b.mean()),
                    "SR_std": float(b.std()),
                }
            )
    out.sort(key=lambda r: (DENSITY_ORDER.get(r["density"], 9), r["cell"]))
    return out


def paired_markdown(paired: list[dict[str, Any]]) -> list[str]:
    if not paired:
        return []
    lines = [
        "",
        f"Paired against `{paired[0]['reference']}` (the same training seed on the same episodes):",
        "",
        "| Cell | Density | AER minus the reference's, per training seed (± SE over episodes) | "
        "over seeds | SR minus the reference's (points), per seed | over seeds |",
        "|---|---|---|---|---|---|",
    ]
    for r in paired:
        aer = ", ".join(f"{x['seed']}: {x['AER']:+.1f} ± {x['AER_se']:.1f}" for x in r["per_seed"])
        sr = ", ".join(f"{x['seed']}: {x['SR']:+.1f}" for x in r["per_seed"])
        lines.append(
            f"| {r['cell']} | {r['density']} | {aer} | {r['AER_mean']:+.1f} ± {r['AER_std']:.1f} | {sr} | "
            f"{r['SR_mean']:+.1f} ± {r['SR_std']:.1f} |"
        )
    return lines


def _pm(row: dict[str, Any] | None, name: str) -> str:
    if row is None:
        return "—"
    return f"{row[f'{name}_mean']:.1f} ± {row[f'{name}_std']:.1f}"


def sweep_markdown(
    spec: Any,
    cells: list[dict[str, Any]],
    criteria: list[dict[str, Any]],
    best: dict[str, Any] | None,
    paired: list[dict[str, Any]] | None = None,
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
    lines += paired_markdown(paired or [])
    if criteria:
        lines += ["", "| Criterion | Cell | Value | Holds |", "|---|---|---|---|"]
        for c in criteria:
            value = "—" if c["value"] is None else f"{c['value']:.2f}"
            holds = {True: "yes", False: "no", None: "not measured (cell or density not in this run)"}
            lines.append(f"| {c['criterion']} | {c['cell']} | {value} | {holds[c['holds']]} |")
    if best is not None:
        lines += [
            "",
            f"Objective: {best['objective']}; best cell: "
            f"**{best['best_cell'] or 'none meets the constraint'}**",
            "",
            "| Front (AER up, AEC down) | AER | AEC | SR (%) |",
            "|---|---|---|---|",
        ]
        for f in best["front"]:
            lines.append(f"| {f['cell']} | {f['AER']:.1f} | {f['AEC']:.2f} | {f['SR']:.1f} |")
    return "\n".join(lines) + "\n"
