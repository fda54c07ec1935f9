"""``wmrmoe report replay EVAL_DIR --episode I [--density D] [--out FILE.gif]``: watch an episode.

Renders one episode that ``wmrmoe eval --record-trajectories N`` recorded as an animated
bird's-eye GIF from the saved poses alone (no Ray, no simulator): the road's lanes, every vehicle
(grey; the ego blue, orange on steps where a safety layer's shield chose the action), the ego's
executed path so far, the time and the frame counter. One frame per recorded pose: the
reset and every step (10 Hz), so a 200-step episode has 201 frames.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from wmrmoe_ray.core.layout import DEFAULT_LAYOUT, VEHICLE_LENGTH, VEHICLE_WIDTH

WINDOW = (-40.0, 110.0)  # [m] shown behind / ahead of the ego


class ReplayError(ValueError):
    """No such recorded episode; the message says what there is."""


def load_episode(eval_dir: Path, episode: int, density: str | None = None) -> dict[str, Any]:
    """The recorded trajectory of evaluation episode ``episode`` (at ``density``, or the first
    density that recorded it)."""
    import pyarrow.parquet as pq

    path = Path(eval_dir) / "trajectories.parquet"
    if not path.exists():
        raise ReplayError(f"{path} does not exist: evaluate with `wmrmoe eval ... --record-trajectories N`")
    rows = pq.read_table(path).to_pylist()
    found = [
        r for r in rows if r["episode"] == episode and (density is None or r["density_level"] == density)
    ]
    if not found:
        have = sorted({(r["density_level"], r["episode"]) for r in rows})
        raise ReplayError(
            f"episode {episode} ({density or 'any density'}) was not recorded; recorded: {have}"
        )
    return found[0]


def _box(x: float, y: float, heading: float) -> list[tuple[float, float]]:
    c, s = math.cos(heading), math.sin(heading)
    hl, hw = VEHICLE_LENGTH / 2, VEHICLE_WIDTH / 2
    return [
        (x + c * dx - s * dy, y + s * dx + c * dy) for dx, dy in ((hl, hw), (hl, -hw), (-hl, -hw), (-hl, hw))
    ]


def render_gif(traj: dict[str, Any], path: Path, fps: float = 10.0) -> int:
    """Write ``traj`` (``load_episode``'s) as a GIF to ``path``; returns the number of frames."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon
    from PIL import Image

    lay = DEFAULT_LAYOUT
    half = lay.lane_width / 2
    y_lo, y_hi = -half, (lay.lanes_count - 1) * lay.lane_width + half
    ego, others, shielded = traj["ego"], traj["others"], traj["shielded"]
    fig, ax = plt.subplots(figsize=(7.5, 1.9), dpi=80)
    frames = []
    for t in range(len(ego)):
        ax.clear()
        x0 = ego[t][0]
        ax.set_xlim(x0 + WINDOW[0], x0 + WINDOW[1])
        ax.set_ylim(y_hi + 1.0, y_lo - 1.0)  # highway-env's y grows downward on screen
        ax.set_facecolor("#d9d9d9")
        for k in range(lay.lanes_count + 1):
            y = y_lo + k * lay.lane_width
            ax.axhline(
                y,
                color="white",
                lw=1.5 if k in (0, lay.lanes_count) else 0.8,
                ls="-" if k in (0, lay.lanes_count) else "--",
            )
        for x, y, h in others[t]:
            if x0 + WINDOW[0] - 10 < x < x0 + WINDOW[1] + 10:
                ax.add_patch(Polygon(_box(x, y, h), closed=True, color="#555555"))
        ax.plot(
            [p[0] for p in ego[: t + 1]], [p[1] for p in ego[: t + 1]], color="#1f77b4", lw=1.2, alpha=0.7
        )
        colour = "#ff7f0e" if shielded[t] else "#1f77b4"
        ax.add_patch(Polygon(_box(*ego[t]), closed=True, color=colour))
        label = f"t = {t / fps:4.1f} s  frame {t + 1}/{len(ego)}" + ("  shield" if shielded[t] else "")
        ax.set_title(f"seed {traj['seed']} ({traj['density_level']}): {label}", fontsize=8, loc="left")
        ax.set_yticks([])
        ax.tick_params(labelsize=6)
        fig.tight_layout(pad=0.3)
        fig.canvas.draw()
        frames.append(
            Image.frombuffer("RGBA", fig.canvas.get_width_height(), fig.canvas.buffer_rgba()).convert("P")
        )
    plt.close(fig)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(
        path, save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0, optimize=False
    )
    return len(frames)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="wmrmoe report replay", description=__doc__.splitlines()[0])
    p.add_argument("eval_dir", help="a `wmrmoe eval --record-trajectories N` output directory")
    p.add_argument("--episode", type=int, default=0, help="episode index within its density (default 0)")
    p.add_argument("--density", default=None, help="low, medium, high (default: the first recorded)")
    p.add_argument("--out", default=None, help="GIF path (default: EVAL_DIR/replay-<density>-<episode>.gif)")
    a = p.parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        traj = load_episode(Path(a.eval_dir), a.episode, a.density)
    except ReplayError as exc:
        print(f"wmrmoe report replay: error: {exc}", file=sys.stderr)
        return 2
    out = Path(a.out) if a.out else Path(a.eval_dir) / f"replay-{traj['density_level']}-{a.episode}.gif"
    n = render_gif(traj, out)
    print(f"{out}: {n} frames ({out.stat().st_size / 1e3:.0f} kB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
