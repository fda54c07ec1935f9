"""Learning curves from a training run's ``results.parquet``, and one table of several evaluations.

``wmrmoe report curves RUN_DIR [--bin-steps N] [--plot FILE]``: SR, AER and AEC of the training
episodes against env steps, in bins of ``N`` env steps. Each iteration row of ``results.parquet``
holds the means over the episodes that *finished in that iteration* (``episodes`` is RLlib's
lifetime count, so an iteration's episode count is its difference to the row before); a bin
averages its iterations weighted by those counts. ``planned`` is the mean over the bin's episodes
of the share of their steps that the planner acted (the rest are the prefill policy's), so the
phases are visible in the table. Below it, the learning check of the issue "The paper's method
drives by itself" (acceptance 3): the training AER of the first ``--check-window`` env steps after
the planner's start against the last ``--check-window`` planned env steps, with its standard error.
Writes ``RUN_DIR/curves.md`` (and the plot when asked) and prints the table. Given a sweep
directory (``wmrmoe tune --out``), one table per cell (e.g. ``algo=sac``) with each bin's mean ± std
over the cell's training seeds, from the rows each trial reported to Tune, and a plot with one line
per cell (the baselines' learning-curve figure). Given groups of ``wmrmoe train`` directories, each
one algorithm's training seeds joined by ``+`` (``A0+A1+A2 B0+B1``: seeds trained one at a time
outside a sweep), the same per group, labelled by its runs' ``algo`` or by ``LABEL=`` before the
group; ``--out FILE`` writes that table.

``wmrmoe report compare EVAL_DIR... [--out FILE]``: one table, the paper's layout, of several
``wmrmoe eval`` outputs, each recomputed from its ``episodes.parquet`` (same harness, same seeds:
``run.json`` is checked so that every row ran the same seed bank and episode count). A second
table splits each row's return into efficiency and comfort and gives its AER minus the first
row's, paired by seed (the same traffic), with the standard error of that difference: the
between-seed spread of AER (about 50 at medium density) hides differences that pairing shows.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

CURVE_METRICS = ("SR", "AER", "AEC")
# routing over training (when the run logged them): the router's weight on each expert and each
# expert's share of the final elites it is distilled toward, means over the planned steps of the
# bin's episodes; lambda is the mean over the bin's iterations
ROUTING = ("w_rl", "w_memory", "w_rule", "elite_rl", "elite_memory", "elite_rule")


class ReportError(ValueError):
    pass


def _read_parquet(path: Path) -> dict[str, np.ndarray]:
    import pyarrow.parquet as pq

    if not path.is_file():
        raise ReportError(f"{path}: not found; give the --out directory of a `wmrmoe train` run.")
    try:
        table = pq.read_table(path)
    except Exception as exc:  # pyarrow raises several types for a damaged file
        raise ReportError(f"{path}: not a readable Parquet file ({exc}).") from exc
    return {name: table.column(name).to_numpy(zero_copy_only=False) for name in table.column_names}


read_results = _read_parquet  # a run's results.parquet as columns (the report page reads it too)


def learning_curve(cols: dict[str, np.ndarray], bin_steps: int) -> list[dict[str, float]]:
    """Episode-weighted means of SR / AER / AEC per bin of ``bin_steps`` env steps."""
    if bin_steps < 1:
        raise ReportError(f"--bin-steps must be >= 1 (got {bin_steps}).")
    for name in ("env_steps", "episodes", *CURVE_METRICS):
        if name not in cols:
            raise ReportError(f"results.parquet has no column {name!r}; was it written by `wmrmoe train`?")
    steps = cols["env_steps"].astype(float)
    lifetime = np.nan_to_num(cols["episodes"].astype(float), nan=0.0)
    lifetime = np.maximum.accumulate(lifetime)
    n_ep = np.diff(lifetime, prepend=0.0)
    rows: list[dict[str, float]] = []
    if len(steps) == 0:
        return rows
    edges = np.arange(0, float(np.nanmax(steps)) + bin_steps, bin_steps)
    bins = np.clip(np.ceil(steps / bin_steps) - 1, 0, None).astype(int)
    for b in range(len(edges) - 1):
        sel = bins == b
        if not sel.any():
            continue
        row: dict[str, float] = {
            "env_steps_from": float(edges[b]),
            "env_steps_to": float(min(edges[b + 1], float(np.nanmax(steps[sel])))),
            "episodes": float(n_ep[sel].sum()),
        }
        for m in (*CURVE_METRICS, "planned_frac", *ROUTING):
            if m not in cols:
                continue
            v = cols[m][sel].astype(float)
            w = n_ep[sel]
            ok = ~np.isnan(v) & (w > 0)
            key = "planned" if m == "planned_frac" else m
            row[key] = float(np.sum(v[ok] * w[ok]) / np.sum(w[ok])) if ok.any() else math.nan
        if "lambda" in cols:
            lam = cols["lambda"][sel].astype(float)
            row["lambda"] = float(np.nanmean(lam)) if np.isfinite(lam).any() else math.nan
        rows.append(row)
    return rows


def learning_check(
    cols: dict[str, np.ndarray], planner_start: float, window: float = 20_000
) -> dict[str, float]:
    """The training AER of the first ``window`` env steps from ``planner_start`` and of the last
    ``window`` env steps of the run, each the episode-weighted mean of its iterations with a
    standard error that treats each iteration as a cluster of episodes (its rows hold means only),
    and their difference in standard errors (the issue's "it learns" test: more than 3)."""
    steps = cols["env_steps"].astype(float)
    lifetime = np.maximum.accumulate(np.nan_to_num(cols["episodes"].astype(float), nan=0.0))
    n_ep = np.diff(lifetime, prepend=0.0)
    aer = cols["AER"].astype(float)
    end = float(np.nanmax(steps)) if len(steps) else math.nan

    def window_mean(lo: float, hi: float) -> tuple[float, float, float]:
        sel = (steps > lo) & (steps <= hi) & ~np.isnan(aer) & (n_ep > 0)
        w, x = n_ep[sel], aer[sel]
        if w.sum() <= 0:
            return math.nan, math.nan, 0.0
        mean = float(np.sum(w * x) / np.sum(w))
        se = float(math.sqrt(np.sum(w**2 * (x - mean) ** 2)) / np.sum(w)) if sel.sum() > 1 else math.nan
        return mean, se, float(w.sum())

    first = window_mean(planner_start, planner_start + window)
    last = window_mean(max(end - window, planner_start), end)  # planned steps only
    diff = last[0] - first[0]
    se = math.hypot(first[1], last[1])
    return {
        "planner_start": float(planner_start),
        "window": float(window),
        "end": end,
        "first_AER": first[0],
        "first_se": first[1],
        "first_episodes": first[2],
        "last_AER": last[0],
        "last_se": last[1],
        "last_episodes": last[2],
        "difference": diff,
        "difference_se": se,
        "z": diff / se if se > 0 else math.nan,
        "overlap": float(end - window < planner_start + window),
    }


def learning_check_line(check: dict[str, float]) -> str:
    c = check
    text = (
        f"Learning check (training AER, episode-weighted, SE over iterations): the first {c['window']:.0f} "
        f"env steps after the planner's start ({c['planner_start']:.0f}) {c['first_AER']:.1f} ± "
        f"{c['first_se']:.1f} ({c['first_episodes']:.0f} episodes), the last {c['window']:.0f} (to "
        f"{c['end']:.0f}) {c['last_AER']:.1f} ± {c['last_se']:.1f} ({c['last_episodes']:.0f} episodes): "
        f"difference {c['difference']:+.1f} ± {c['difference_se']:.1f} = {c['z']:.1f} standard errors"
    )
    if c["overlap"]:
        text += " (the two windows overlap: the run is shorter than two windows after the planner's start)"
    return text + ".\n"


def _planner_start(run: Path, cols: dict[str, np.ndarray]) -> float | None:
    """The run's ``training.planner_start_steps`` (config.json), else the first planned iteration."""
    try:
        method = json.loads((run / "config.json").read_text())["method"]
        return float(method["training"]["planner_start_steps"])
    except (OSError, ValueError, KeyError, TypeError):
        pass
    if "planned_frac" in cols:
        planned = np.nan_to_num(cols["planned_frac"].astype(float)) > 0
        if planned.any():
            return float(cols["env_steps"][np.argmax(planned)])
    return None


def curve_markdown(rows: Sequence[dict[str, float]]) -> str:
    has_planned = any("planned" in r for r in rows)
    head = "| env steps | episodes | SR (%) | AER | AEC |" + (" planned |" if has_planned else "")
    sep = "|---|---|---|---|---|" + ("---|" if has_planned else "")
    out = [head, sep]

    def f(x: float, nd: int = 1) -> str:
        return "-" if x is None or math.isnan(x) else f"{x:.{nd}f}"

    groups = [
        (g, f"{label} rl / memory / rule") for g, label in (("w", "router weight"), ("elite", "elite share"))
    ]
    groups = [(g, label) for g, label in groups if any(f"{g}_rl" in r for r in rows)]
    has_lambda = any("lambda" in r for r in rows)
    for _, label in groups:
        out[0] += f" {label} |"
        out[1] += "---|"
    if has_lambda:
        out[0] += " lambda |"
        out[1] += "---|"

    for r in rows:
        line = (
            f"| {int(r['env_steps_from'])}-{int(r['env_steps_to'])} | {int(r['episodes'])} | "
            f"{f(r['SR'])} | {f(r['AER'])} | {f(r['AEC'], 2)} |"
        )
        if has_planned:
            line += f" {f(r.get('planned', math.nan), 2)} |"
        for g, _ in groups:
            line += (
                " " + " / ".join(f(r.get(f"{g}_{e}", math.nan), 2) for e in ("rl", "memory", "rule")) + " |"
            )
        if has_lambda:
            line += f" {f(r.get('lambda', math.nan), 1)} |"
        out.append(line)
    return "\n".join(out) + "\n"


def plot_curve(rows: Sequence[dict[str, float]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [0.5 * (r["env_steps_from"] + r["env_steps_to"]) for r in rows]
    routing = any("w_rl" in r for r in rows)
    fig, axes = plt.subplots(1, 4 if routing else 3, figsize=(17 if routing else 13, 3.6))
    if routing:  # the router's weights (lines) and the elite shares they are distilled toward (dots)
        ax = axes[3]
        for e, colour in zip(("rl", "memory", "rule"), ("C0", "C1", "C2"), strict=True):
            ax.plot(x, [r.get(f"w_{e}", math.nan) for r in rows], color=colour, label=f"w {e}")
            if any(f"elite_{e}" in r for r in rows):
                ax.plot(x, [r.get(f"elite_{e}", math.nan) for r in rows], color=colour, ls=":", marker=".")
        ax.set_ylim(0, 1)
        ax.set_xlabel("env steps")
        ax.set_ylabel("router weight (dotted: elite share)")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    for ax, m, label in zip(axes, CURVE_METRICS, ("SR (%)", "AER", "AEC"), strict=False):
        ax.plot(x, [r[m] for r in rows], marker="o", ms=3)
        ax.set_xlabel("env steps")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        starts = [r["env_steps_from"] for r in rows if r.get("planned", 0.0) > 0.5]
        if starts:
            ax.axvline(starts[0], color="grey", ls="--", lw=1, label="bins where the planner acts")
    if any(ax.get_legend_handles_labels()[0] for ax in axes[:1]):
        axes[0].legend(loc="lower right", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def sweep_trial_rows(sweep: Path) -> list[tuple[str, int, dict[str, np.ndarray]]]:
    """``(cell label, training seed, columns)`` of each trial of a sweep directory, from the rows
    its trial reported to Tune (``tune/<name>/<trial>/result.json``, one JSON object per iteration)."""
    from wmrmoe_ray.tune.spec import SEED_KEY, cell_label

    name = json.loads((sweep / "sweep.json").read_text())["spec"]["name"]
    out = []
    for trial in sorted((sweep / "tune" / name).glob("*/result.json")):
        params = json.loads((trial.parent / "params.json").read_text())
        cell = dict(params.get("cell") or {})
        rows = [json.loads(line) for line in trial.read_text().splitlines() if line.strip()]
        if not rows:
            continue
        keys = ("env_steps", "episodes", *CURVE_METRICS, *ROUTING)
        cols = {k: np.array([math.nan if r.get(k) is None else float(r[k]) for r in rows]) for k in keys}
        for k in ROUTING:  # baselines report no routing: leave their columns out
            if np.isnan(cols[k]).all():
                del cols[k]
        out.append((cell_label(cell), int(cell.get(SEED_KEY, 0)), cols))
    if not out:
        raise ReportError(f"{sweep}: no trial has reported yet (tune/{name}/*/result.json).")
    return out


def sweep_curves(sweep: Path, bin_steps: int) -> dict[str, list[dict[str, float]]]:
    """Per cell: per bin of ``bin_steps`` env steps, each metric's mean and std over the cell's
    training seeds (each seed's bin an episode-weighted mean, :func:`learning_curve`)."""
    return group_curves([(cell, cols) for cell, _seed, cols in sweep_trial_rows(sweep)], bin_steps)


def run_group_rows(groups: Sequence[str]) -> list[tuple[str, dict[str, np.ndarray]]]:
    """``(group label, columns)`` of every run of every group: ``[LABEL=]DIR+DIR+...``, the
    ``+``-joined run directories of one algorithm's training seeds (trained one at a time outside a
    sweep). Without ``LABEL=`` a group is labelled by its runs' ``algo`` (``config.json``), with its
    first run's name added where two groups train the same algo."""
    parsed = [_group_arg(arg) for arg in groups]
    for arg, (_, runs) in zip(groups, parsed, strict=True):
        if not runs:
            raise ReportError(f"{arg!r}: no run directory; give DIR+DIR or LABEL=DIR+DIR.")
    algos = [label or _group_algo(runs) for label, runs in parsed]
    out = []
    for (label, runs), algo in zip(parsed, algos, strict=True):
        if label is None:
            label = f"algo={algo}" if algos.count(algo) == 1 else f"algo={algo} ({runs[0].name})"
        out += [(label, _read_parquet(run / "results.parquet")) for run in runs]
    return out


def _group_arg(arg: str) -> tuple[str | None, list[Path]]:
    """``[LABEL=]DIR+DIR+...`` as its label (``None`` without one) and its run directories; an
    ``=`` after a ``/`` belongs to a path, not to a label."""
    label, sep, rest = arg.partition("=")
    if not sep or "/" in label:
        label, rest = "", arg
    return label or None, [Path(d) for d in rest.split("+") if d]


def _group_algo(runs: Sequence[Path]) -> str:
    names = set()
    for run in runs:
        try:
            names.add(str(json.loads((run / "config.json").read_text()).get("algo", "wmrmoe")))
        except (OSError, ValueError) as exc:
            raise ReportError(
                f"{run}/config.json: not readable ({exc}); give `wmrmoe train --out` directories, "
                "or name the group: LABEL=DIR+DIR."
            ) from exc
    if len(names) != 1:
        raise ReportError(
            f"{'+'.join(map(str, runs))}: its runs trained different algos ({sorted(names)}); "
            "join one algorithm's seeds with '+'."
        )
    return names.pop()


def _until(cols: dict[str, np.ndarray], max_steps: float) -> dict[str, np.ndarray]:
    keep = cols["env_steps"].astype(float) <= max_steps
    return {k: v[keep] for k, v in cols.items()}


def group_curves(
    items: Sequence[tuple[str, dict[str, np.ndarray]]], bin_steps: int
) -> dict[str, list[dict[str, float]]]:
    """Per group label of ``items`` (one ``(label, columns)`` per training seed): per bin, each
    metric's mean and std over the group's seeds."""
    if bin_steps < 1:
        raise ReportError(f"--bin-steps must be >= 1 (got {bin_steps}).")
    by_cell: dict[str, list[list[dict[str, float]]]] = {}
    for cell, cols in items:
        by_cell.setdefault(cell, []).append(learning_curve(cols, bin_steps))
    out: dict[str, list[dict[str, float]]] = {}
    for cell, curves in by_cell.items():
        bins: dict[float, list[dict[str, float]]] = {}
        for curve in curves:
            for row in curve:
                bins.setdefault(row["env_steps_from"], []).append(row)
        rows = []
        for start in sorted(bins):
            group = bins[start]
            row = {
                "env_steps_from": start,
                "env_steps_to": max(r["env_steps_to"] for r in group),
                "seeds": len(group),
            }
            for m in (*CURVE_METRICS, *ROUTING):
                v = np.array([r[m] for r in group if not math.isnan(r.get(m, math.nan))])
                if m in CURVE_METRICS or len(v):
                    row[m] = float(v.mean()) if len(v) else math.nan
                    row[f"{m}_std"] = float(v.std()) if len(v) else math.nan
            rows.append(row)
        out[cell] = rows
    return out


def sweep_curves_markdown(curves: dict[str, list[dict[str, float]]]) -> str:
    out = []
    for cell, rows in curves.items():
        routing = [m for m in ROUTING if any(m in r for r in rows)]
        head = ["SR (%)", "AER", "AEC", *routing]
        out += [
            f"### {cell}",
            "",
            "| env steps | seeds | " + " | ".join(head) + " |",
            "|---|---|" + "---|" * len(head),
        ]
        for r in rows:
            cells = [f"{r[m]:.1f} ± {r[m + '_std']:.1f}" for m in CURVE_METRICS]
            cells += [f"{r[m]:.3f} ± {r[m + '_std']:.3f}" if m in r else "-" for m in routing]
            out.append(
                f"| {r['env_steps_from']:.0f}-{r['env_steps_to']:.0f} | {r['seeds']} | {' | '.join(cells)} |"
            )
        out.append("")
    return "\n".join(out)


def _routed(rows: Sequence[dict[str, float]]) -> bool:
    """Whether a cell's rows hold router weights that move (a fixed split, such as SafeDreamer's
    ``planner.fixed_weights``, has no router to draw)."""
    for m in ("w_rl", "w_memory", "w_rule"):
        v = np.array([r[m] for r in rows if m in r and not math.isnan(r[m])])
        if len(v) and float(np.ptp(v)) > 1e-6:
            return True
    return False


def plot_sweep_curves(curves: dict[str, list[dict[str, float]]], path: Path, title: str) -> None:
    """SR, AER and AEC against env steps, one line per cell, shaded ± std over its seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    routed = [cell for cell, rows in curves.items() if _routed(rows)]
    fig, axes = plt.subplots(1, 3 + len(routed), figsize=(14 + 4.6 * len(routed), 3.8), squeeze=False)
    axes = axes[0]
    for k, (cell, rows) in enumerate(curves.items()):
        x = np.array([0.5 * (r["env_steps_from"] + r["env_steps_to"]) for r in rows])
        for ax, m in zip(axes, CURVE_METRICS, strict=False):
            y = np.array([r[m] for r in rows])
            sd = np.array([r[f"{m}_std"] for r in rows])
            ax.plot(x, y, color=f"C{k}", label=cell, marker="o", ms=2)
            ax.fill_between(x, y - sd, y + sd, color=f"C{k}", alpha=0.2)
    # routing over training (paper: rule-dominated early, RL-dominated late), one panel per cell
    for ax, cell in zip(axes[3:], routed, strict=True):
        rows = curves[cell]
        for j, m in enumerate(("w_rl", "w_memory", "w_rule")):
            pts = [
                (0.5 * (r["env_steps_from"] + r["env_steps_to"]), r[m], r[f"{m}_std"]) for r in rows if m in r
            ]
            if pts:
                x, y, sd = (np.array(v) for v in zip(*pts, strict=True))
                ax.plot(x, y, color=("tab:blue", "tab:green", "tab:red")[j], label=m, marker="o", ms=2)
                ax.fill_between(x, y - sd, y + sd, color=("tab:blue", "tab:green", "tab:red")[j], alpha=0.2)
        ax.set_ylim(0, 1)
        ax.set_title(f"router weights: {cell}", fontsize=9)
        ax.set_xlabel("env steps")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    for ax, label in zip(axes, ("SR (%)", "AER", "AEC"), strict=False):
        ax.set_xlabel("env steps")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _curves_main(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(prog="wmrmoe report curves", description=__doc__.split("\n\n")[1])
    p.add_argument(
        "run",
        nargs="+",
        help="the --out directory of `wmrmoe train`, or of `wmrmoe tune` (a sweep); or groups of "
        "`wmrmoe train` directories, each one algorithm's seeds joined by '+', optionally named "
        "(A0+A1+A2 NAME=B0+B1)",
    )
    p.add_argument("--out", help="with groups of runs: also write the markdown table here")
    p.add_argument(
        "--max-env-steps",
        type=float,
        default=None,
        help="with groups of runs: leave out iterations past this many env steps (runs trained "
        "to different budgets compared at the shortest one's)",
    )
    p.add_argument("--bin-steps", type=int, default=5000, help="env steps per bin (default 5000)")
    p.add_argument("--plot", help="also write a PNG of the three curves here")
    p.add_argument(
        "--check-window",
        type=float,
        default=20_000,
        help="env steps of the learning check's two windows (default 20000; 0: no check)",
    )
    a = p.parse_args(argv)
    grouped = len(a.run) > 1 or "+" in a.run[0] or _group_arg(a.run[0])[0] is not None
    if grouped:  # groups of runs: per group, mean ± std over its seeds
        if a.max_env_steps is not None and not a.max_env_steps > 0:
            raise ReportError(f"--max-env-steps must be > 0 (got {a.max_env_steps}).")
        items = run_group_rows(a.run)
        if a.max_env_steps is not None:
            items = [(label, _until(cols, a.max_env_steps)) for label, cols in items]
        curves = group_curves(items, a.bin_steps)
        md = sweep_curves_markdown(curves)
        if a.out:
            Path(a.out).write_text(
                f"# Learning curves (mean ± std over training seeds): {' '.join(a.run)}\n\n{md}"
            )
        if a.plot:
            plot_sweep_curves(curves, Path(a.plot), "training episodes per algorithm, ± std over seeds")
        print(md, end="")
        return 0
    run = Path(a.run[0])
    if (run / "sweep.json").is_file():  # a sweep: per cell, mean ± std over its training seeds
        curves = sweep_curves(run, a.bin_steps)
        md = sweep_curves_markdown(curves)
        (run / "curves.md").write_text(f"# Learning curves: {run} (mean ± std over training seeds)\n\n{md}")
        if a.plot:
            plot_sweep_curves(curves, Path(a.plot), f"training episodes per cell, ± std over seeds ({run})")
        print(md, end="")
        return 0
    cols = _read_parquet(run / "results.parquet")
    rows = learning_curve(cols, a.bin_steps)
    if not rows:
        raise ReportError(f"{run}/results.parquet has no iterations yet.")
    md = curve_markdown(rows)
    start = _planner_start(run, cols)
    if a.check_window > 0 and start is not None and float(np.nanmax(cols["env_steps"])) > start:
        md += "\n" + learning_check_line(learning_check(cols, start, a.check_window))
    (run / "curves.md").write_text(f"# Learning curve: {run}\n\n{md}")
    if a.plot:
        plot_curve(rows, Path(a.plot), f"WM-RMoE training episodes ({run})")
    print(md, end="")
    return 0


def compare_rows(eval_dirs: Sequence[Path]) -> tuple[list[tuple[str, dict[str, Any]]], dict[str, Any]]:
    from wmrmoe_ray.eval.outputs import read_parquet_records
    from wmrmoe_ray.report.summary import summarise

    out = []
    ref: dict[str, Any] | None = None
    ref_records: list[dict[str, Any]] | None = None
    for d in eval_dirs:
        path = d / "episodes.parquet"
        if not path.is_file():
            raise ReportError(f"{path}: not found; give the --out directory of a `wmrmoe eval` run.")
        try:
            records = read_parquet_records(path)
        except Exception as exc:  # pyarrow raises several types for a damaged file
            raise ReportError(f"{path}: not a readable Parquet file ({exc}).") from exc
        policies = sorted({str(r["policy"]) for r in records})
        run_json = d / "run.json"
        meta = json.loads(run_json.read_text()) if run_json.is_file() else {}
        key = {
            "seed_bank": meta.get("seed_bank"),
            "seeds": meta.get("seeds"),
            "episodes_per_density": meta.get("episodes_per_density"),
        }
        if ref is None:
            ref = key
        elif key != ref:
            raise ReportError(
                f"{d}: ran {key}, but {eval_dirs[0]} ran {ref}; compare evaluations of the same "
                "seed bank and episode count."
            )
        summary = summarise(records)
        if ref_records is None:
            ref_records = records
        paired = _paired(records, ref_records) if records is not ref_records else {}
        for level, entry in summary.items():
            rows = [r for r in records if str(r["density_level"]) == level]
            for name in ("return_effi", "return_comf"):
                vals = [float(r[name]) for r in rows if r.get(name) is not None]
                entry[name] = float(np.mean(vals)) if vals else float("nan")
            if level in paired:
                entry["paired_aer_diff"] = paired[level]
        out.append((" / ".join(policies), summary))
    names = [n for n, _ in out]
    if len(set(names)) < len(names):  # the same policy twice: tell the rows apart by directory
        out = [(f"{n} ({d.name})", s) for (n, s), d in zip(out, eval_dirs, strict=True)]
    return out, ref or {}


def _paired(records: Sequence[dict[str, Any]], ref: Sequence[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Per density: mean and standard error of ``return - ref return`` over the seeds both ran."""
    ref_return = {(str(r["density_level"]), int(r["seed"])): float(r["return"]) for r in ref if "seed" in r}
    diffs: dict[str, list[float]] = {}
    for r in records:
        key = (str(r["density_level"]), int(r["seed"])) if "seed" in r else None
        if key in ref_return:
            diffs.setdefault(key[0], []).append(float(r["return"]) - ref_return[key])
    out = {}
    for level, d in diffs.items():
        x = np.array(d)
        se = float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else float("nan")
        out[level] = {"mean": float(x.mean()), "se": se, "episodes": len(x)}
    return out


def compare_markdown(rows: Sequence[tuple[str, dict[str, Any]]]) -> str:
    from wmrmoe_ray.report.summary import paper_table

    lines = [
        paper_table(rows),
        "",
        "| Algorithm | Density | Episodes | AS (m/s) | ATD (m) | crashes | departures | efficiency | "
        "comfort | AER minus the first row's (paired by seed) |",
    ]
    lines.append("|---|---|---|---|---|---|---|---|---|---|")
    for name, s in rows:
        for lv, e in s.items():
            p = e.get("paired_aer_diff")
            diff = f"{p['mean']:+.1f} ± {p['se']:.1f} ({p['episodes']} seeds)" if p else "-"
            lines.append(
                f"| {name} | {lv} | {e['episodes']} | {e['AS']['mean']:.1f} ± {e['AS']['std']:.1f} | "
                f"{e['ATD']['mean']:.1f} ± {e['ATD']['std']:.1f} | {e['crashes']} | {e['departures']} | "
                f"{e['return_effi']:.1f} | {e['return_comf']:.1f} | {diff} |"
            )
    return "\n".join(lines) + "\n"


def _compare_main(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(prog="wmrmoe report compare", description=__doc__.split("\n\n")[2])
    p.add_argument("evals", nargs="+", help="`wmrmoe eval --out` directories")
    p.add_argument("--out", help="also write the table to this file")
    a = p.parse_args(argv)
    rows, _ = compare_rows([Path(d) for d in a.evals])
    md = compare_markdown(rows)
    if a.out:
        Path(a.out).write_text(md)
    print(md, end="")
    return 0


def _run(name: str, func: Any, argv: Sequence[str] | None) -> int:
    try:
        return func(list(sys.argv[1:] if argv is None else argv))
    except ReportError as exc:
        print(f"wmrmoe report {name}: error: {exc}", file=sys.stderr)
        return 2


def curves_main(argv: Sequence[str] | None = None) -> int:
    return _run("curves", _curves_main, argv)


def compare_main(argv: Sequence[str] | None = None) -> int:
    return _run("compare", _compare_main, argv)


if __name__ == "__main__":
    sys.exit(curves_main())
