"""``wmrmoe report html DIR... --out OUT``: one static page of results, from saved records only.

Each ``DIR`` may be:

- an evaluation (``wmrmoe eval --out`` or a ``results/`` entry: ``summary.json`` + ``run.json``):
  a row of the density table; with ``trajectories.parquet`` also the replay GIF of its first
  recorded episode (``wmrmoe report replay``);
- a training run (``wmrmoe train --out``: ``results.parquet``): its binned learning curve as a
  figure (``wmrmoe report curves``);
- a sweep (``wmrmoe tune --out``: ``summary.md``): its summary as text, and for a search with an
  objective its AER against AEC front as a figure (``wmrmoe report front``);
- recorded decisions (``wmrmoe record plans --out``: ``plans.npz``): the mode, routing and
  rollout-fidelity figures and their tables (``wmrmoe report plans``).

Writes ``OUT/index.html`` and the figures beside it; no Ray, no simulator.
"""

from __future__ import annotations

import argparse
import html
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from wmrmoe_ray.report.summary import density_cells
from wmrmoe_ray.report.table import read_result, row_label

STYLE = (
    "body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}"
    "table{border-collapse:collapse;font-size:13px}"
    "td,th{border:1px solid #bbb;padding:3px 6px;text-align:right}"
    "th:first-child,td:first-child{text-align:left}h2{margin-top:1.6em}img{max-width:100%}"
    "pre{background:#f4f4f4;padding:8px;overflow-x:auto;font-size:12px}"
)


class HtmlError(ValueError):
    """An input directory holds nothing the page can show; the message names it."""


def _density_table(evals: list[tuple[str, dict[str, Any]]]) -> str:
    levels, cells = density_cells(evals, ordered=True)
    head = "".join(f"<th>{html.escape(lv)} {m}</th>" for lv in levels for m in ("SR (%)", "AER", "AEC"))
    rows = [
        f"<tr><td>{html.escape(name)}</td>" + "".join(f"<td>{c}</td>" for c in row) + "</tr>"
        for name, row in cells
    ]
    return f"<table><tr><th>policy</th>{head}</tr>{''.join(rows)}</table>"


def build(inputs: Sequence[Path], out: Path, bin_steps: int = 5000) -> dict[str, Any]:
    """Write the page; returns what it holds (``evaluations``, ``curves``, ``replays``, ``sweeps``,
    ``fronts``, ``plans``)."""
    from wmrmoe_ray.report.curves import learning_curve, plot_curve, read_results
    from wmrmoe_ray.report.replay import load_episode, render_gif

    out.mkdir(parents=True, exist_ok=True)
    evals: list[tuple[str, dict[str, Any]]] = []
    sections: list[str] = []
    kinds = ("evaluations", "curves", "replays", "sweeps", "fronts", "plans")
    held: dict[str, list[str]] = {k: [] for k in kinds}
    for i, d in enumerate(Path(p) for p in inputs):
        shown = False
        if (d / "summary.json").exists() and (d / "run.json").exists():
            summary, run = read_result(d)
            evals.append((row_label(run), summary))
            held["evaluations"].append(str(d))
            shown = True
            if (d / "trajectories.parquet").exists():
                traj = load_episode(d, 0)
                gif = f"replay-{i}.gif"
                frames = render_gif(traj, out / gif)
                sections.append(
                    f"<h2>Replay: {html.escape(row_label(run))}</h2>"
                    f"<p>episode 0 ({traj['density_level']}, seed {traj['seed']}), {frames} frames at 10 Hz; "
                    "the ego is blue, orange where a shield acted.</p>"
                    f'<img src="{gif}" alt="replay of {html.escape(str(d))}">'
                )
                held["replays"].append(gif)
        if (d / "results.parquet").exists() and not (d / "sweep.json").exists():
            rows = learning_curve(read_results(d / "results.parquet"), bin_steps)
            if rows:
                png = f"curve-{i}.png"
                plot_curve(rows, out / png, f"{d.name}: training episodes, {bin_steps} env-step bins")
                sections.append(
                    f'<h2>Learning curve: {html.escape(d.name)}</h2><img src="{png}" alt="curve">'
                )
                held["curves"].append(png)
            shown = True
        if (d / "summary.md").exists() and (d / "sweep.json").exists():
            sections.append(
                f"<h2>Sweep: {html.escape(d.name)}</h2>"
                f"<pre>{html.escape((d / 'summary.md').read_text())}</pre>"
            )
            held["sweeps"].append(str(d))
            shown = True
            from wmrmoe_ray.report.front import load_front, plot_front

            try:
                front = load_front(d)
            except ValueError:  # a sweep without an objective has no front
                front = None
            if front is not None:
                png = f"front-{i}.png"
                plot_front(front, out / png)
                sections.append(f'<img src="{png}" alt="front of {html.escape(d.name)}">')
                held["fronts"].append(png)
        if (d / "plans.npz").exists() and (d / "meta.json").exists():
            from wmrmoe_ray.report.plans import build as build_plans

            text, files = build_plans(d, out, prefix=f"plans-{i}-")
            sections.append(
                f"<h2>Recorded decisions: {html.escape(d.name)}</h2>"
                + "".join(f'<img src="{f}" alt="{html.escape(n)}">' for n, f in files.items())
                + f"<pre>{html.escape(text)}</pre>"
            )
            held["plans"].append(str(d))
            shown = True
        if not shown:
            raise HtmlError(
                f"{d}: no evaluation (summary.json + run.json), training run (results.parquet), sweep"
                " or recorded decisions (plans.npz)"
            )
    body = ["<h1>wmrmoe_ray results</h1>"]
    if evals:
        body.append(
            "<h2>Evaluations</h2><p>mean ± std over episodes, per density</p>" + _density_table(evals)
        )
    head = f"<meta charset='utf-8'><title>wmrmoe_ray results</title><style>{STYLE}</style>"
    page = f"<!doctype html><html><head>{head}</head><body>{''.join(body + sections)}</body></html>"
    (out / "index.html").write_text(page)
    return held


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="wmrmoe report html", description=__doc__.splitlines()[0])
    p.add_argument("dirs", nargs="+", help="evaluation, training-run or sweep directories")
    p.add_argument("--out", required=True, help="directory of the page (index.html)")
    p.add_argument("--bin-steps", type=int, default=5000, help="env steps per learning-curve bin")
    a = p.parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        held = build([Path(d) for d in a.dirs], Path(a.out), a.bin_steps)
    except ValueError as exc:  # HtmlError, and the readers' errors (all ValueErrors)
        print(f"wmrmoe report html: error: {exc}", file=sys.stderr)
        return 2
    print(
        f"{a.out}/index.html: {len(held['evaluations'])} evaluation(s), {len(held['curves'])} curve(s), "
        f"{len(held['replays'])} replay(s), {len(held['sweeps'])} sweep(s)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
