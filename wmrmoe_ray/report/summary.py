"""Per-density summaries of per-episode records, as JSON and as a Markdown table.

Metrics (paper Sec. IV-D): AER = mean episode return, AEC = mean episode cost, SR = percentage of
episodes with no collision and no road departure, AS = mean forward speed [m/s], ATD = mean
longitudinal distance travelled [m]. Each is reported as mean and standard deviation over episodes
(population std, ``ddof = 0``).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

METRICS = {  # summary name -> (record column, scale)
    "AER": ("return", 1.0),
    "AEC": ("cost", 1.0),
    "SR": ("success", 100.0),
    "AS": ("mean_speed", 1.0),
    "ATD": ("distance", 1.0),
}
DENSITY_ORDER = {"low": 0, "medium": 1, "high": 2}


def _stat(values: np.ndarray) -> dict[str, float]:
    return {"mean": float(np.mean(values)), "std": float(np.std(values))}


def summarise(records: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    """``{density: {"AER": {"mean", "std"}, ..., "episodes": n, "density_measured": {...}}}``."""
    by_density: dict[str, list[Mapping[str, Any]]] = {}
    for rec in records:
        by_density.setdefault(str(rec["density_level"]), []).append(rec)
    out: dict[str, Any] = {}
    for level in sorted(by_density, key=lambda d: (DENSITY_ORDER.get(d, 9), d)):
        rows = by_density[level]
        entry: dict[str, Any] = {}
        for name, (col, scale) in METRICS.items():
            entry[name] = _stat(np.array([float(r[col]) for r in rows]) * scale)
        entry["episodes"] = len(rows)
        measured = np.array([float(r["density_measured"]) for r in rows])
        rho0 = float(rows[0]["density_rho0"])
        entry["density_measured"] = {
            **_stat(measured),
            "unit": "vehicles/km/lane",
            "rho0": rho0,
            "ratio_to_rho0": float(np.mean(measured) / rho0),
        }
        entry["crashes"] = int(sum(bool(r["crashed"]) for r in rows))
        entry["departures"] = int(sum(bool(r["offroad"]) for r in rows))
        out[level] = entry
    return out


def density_cells(
    rows: Sequence[tuple[str, Mapping[str, Any]]], ordered: bool = False
) -> tuple[list[str], list[tuple[str, list[str]]]]:
    """The densities of ``rows`` (first-seen order, or low / medium / high with ``ordered``) and, per
    ``(name, summary)``, its SR, AER, AEC cells as ``mean ± std`` per density (``-`` where absent)."""
    levels: list[str] = []
    for _, summary in rows:
        levels += [lv for lv in summary if lv not in levels]
    if ordered:
        levels.sort(key=lambda lv: (DENSITY_ORDER.get(lv, 9), lv))
    out = []
    for name, summary in rows:
        cells = []
        for lv in levels:
            for m in ("SR", "AER", "AEC"):
                s = summary.get(lv)
                cells.append(f"{s[m]['mean']:.1f} ± {s[m]['std']:.1f}" if s is not None else "-")
        out.append((name, cells))
    return levels, out


def paper_table(rows: Sequence[tuple[str, Mapping[str, Any]]]) -> str:
    """The paper's Table (density comparison) layout: one row per ``(algorithm, summary)``; a
    density that an algorithm was not evaluated at shows ``-``; densities in low / medium / high order."""
    levels, cells = density_cells(rows, ordered=True)
    head = "| Algorithm | " + " | ".join(f"{lv} SR (%) | {lv} AER | {lv} AEC" for lv in levels) + " |"
    lines = [head, "|---|" + "---|" * (3 * len(levels))]
    lines += [f"| {name} | " + " | ".join(row) + " |" for name, row in cells]
    return "\n".join(lines)


def markdown_table(summary: Mapping[str, Any], policy: str) -> str:
    """The paper's Table (density comparison) layout, plus a long per-density table."""
    levels = list(summary)
    wide = paper_table([(policy, summary)])
    long_rows = [
        "| Density | Episodes | SR (%) | AER | AEC | AS (m/s) | ATD (m) | measured density "
        "(veh/km/lane) | / rho0 |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for lv in levels:
        s = summary[lv]
        d = s["density_measured"]
        metric_cells = " | ".join(
            f"{s[m]['mean']:.1f} ± {s[m]['std']:.1f}" for m in ("SR", "AER", "AEC", "AS", "ATD")
        )
        long_rows.append(
            f"| {lv} | {s['episodes']} | {metric_cells} | {d['mean']:.2f} ± {d['std']:.2f} | "
            f"{d['ratio_to_rho0']:.3f} |"
        )
    return f"## {policy}\n\n{wide}\n\n" + "\n".join(long_rows) + "\n"
