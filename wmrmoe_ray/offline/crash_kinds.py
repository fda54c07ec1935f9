"""What kind of collisions a policy has: a taxonomy from recorded evaluation trajectories.

``python -m wmrmoe_ray.offline.crash_kinds EVAL_DIR [EVAL_DIR ...] [--lookback 10] [--json OUT]``

``EVAL_DIR`` is a ``wmrmoe eval ... --record-trajectories N`` output (``episodes.parquet`` and
``trajectories.parquet``). For every recorded episode that ended in a collision, the vehicle
struck is the other vehicle nearest the ego in the last recorded frame, and the collision is
classed by the two cars' lanes ``lookback`` steps (1 s at 10 Hz) before it:

- ``rear-end (ego into the car ahead)``: same lane then, the other car ahead;
- ``struck from behind``: same lane then, the other car behind;
- ``ego's lane change``: different lanes then, and the ego moved farther sideways than the other
  car over those steps;
- ``other's lane change``: different lanes then, the other car moved farther sideways.

Beside each class: the ego's speed and the closing speed (the gap's rate of decrease) at the
look-back point, from the recorded positions (x differences over one step). No Ray, no model.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from wmrmoe_ray.core.layout import DEFAULT_LAYOUT
from wmrmoe_ray.envs.config import CMDPConfig

KINDS = (
    "rear-end (ego into the car ahead)",
    "struck from behind",
    "ego's lane change",
    "other's lane change",
)
DT = 1.0 / CMDPConfig().policy_frequency  # [s] one env step (the recordings' default env)


def classify(
    ego: np.ndarray, others: np.ndarray, lookback: int = 10, lane_width: float = DEFAULT_LAYOUT.lane_width
) -> dict[str, Any]:
    """One collision: ``ego (T, 3)`` and ``others (T, V, 3)`` poses (x, y, heading), the last frame
    the collision's. Returns its kind, the struck vehicle's index and the speeds at the look-back."""
    if ego.shape[0] < 2 or others.shape[1] == 0:
        raise ValueError("a collision needs at least two recorded frames and another vehicle")
    last = ego.shape[0] - 1
    d = np.hypot(others[last, :, 0] - ego[last, 0], others[last, :, 1] - ego[last, 1])
    v = int(np.argmin(d))
    k = max(last - lookback, 0)
    same_lane = round(ego[k, 1] / lane_width) == round(others[k, v, 1] / lane_width)
    ahead = others[k, v, 0] > ego[k, 0]
    if same_lane:
        kind = KINDS[0] if ahead else KINDS[1]
    else:
        ego_side = abs(ego[last, 1] - ego[k, 1])
        other_side = abs(others[last, v, 1] - others[k, v, 1])
        kind = KINDS[2] if ego_side >= other_side else KINDS[3]
    k1 = min(k + 1, last)
    ego_speed = (ego[k1, 0] - ego[k, 0]) / DT if k1 > k else float("nan")
    other_speed = (others[k1, v, 0] - others[k, v, 0]) / DT if k1 > k else float("nan")
    closing = (ego_speed - other_speed) * (1.0 if ahead else -1.0)
    return {
        "kind": kind,
        "vehicle": v,
        "ego_speed": float(ego_speed),
        "closing_speed": float(closing),
        "gap_x": float(abs(others[k, v, 0] - ego[k, 0])),
    }


def crash_kinds(eval_dirs: Sequence[str], lookback: int = 10) -> dict[str, Any]:
    """Every recorded collision of ``eval_dirs`` classed (module docstring), with counts per kind."""
    import pyarrow.parquet as pq

    rows: list[dict[str, Any]] = []
    recorded = 0
    for d in eval_dirs:
        path = Path(d)
        traj_file, ep_file = path / "trajectories.parquet", path / "episodes.parquet"
        for f in (traj_file, ep_file):
            if not f.exists():
                raise FileNotFoundError(
                    f"{f} does not exist: evaluate with `wmrmoe eval ... --record-trajectories N --out {d}`"
                )
        episodes = {(r["density_level"], r["seed"]): r for r in pq.read_table(ep_file).to_pylist()}
        for t in pq.read_table(traj_file).to_pylist():
            recorded += 1
            ep = episodes[(t["density_level"], t["seed"])]
            if not ep["crashed"]:
                continue
            ego = np.asarray(t["ego"], dtype=np.float64)
            others = np.asarray(t["others"], dtype=np.float64)
            row = classify(ego, others, lookback)
            rows.append({"eval_dir": d, "density": t["density_level"], "seed": int(t["seed"]), **row})
    summary = {}
    for kind in KINDS:
        sel = [r for r in rows if r["kind"] == kind]
        summary[kind] = {
            "collisions": len(sel),
            "ego_speed": float(np.median([r["ego_speed"] for r in sel])) if sel else None,
            "closing_speed": float(np.median([r["closing_speed"] for r in sel])) if sel else None,
        }
    return {
        "recorded_episodes": recorded,
        "collisions": len(rows),
        "lookback": lookback,
        "kinds": summary,
        "rows": rows,
    }


def markdown(result: dict[str, Any]) -> str:
    lines = [
        f"{result['collisions']} collisions in {result['recorded_episodes']} recorded episodes "
        f"(lanes and speeds {result['lookback']} steps before each)",
        "",
        "| kind | collisions | ego speed (m/s, median) | closing speed (m/s, median) |",
        "|---|---|---|---|",
    ]
    for kind, s in result["kinds"].items():
        if s["collisions"]:
            lines.append(f"| {kind} | {s['collisions']} | {s['ego_speed']:.1f} | {s['closing_speed']:.1f} |")
        else:
            lines.append(f"| {kind} | 0 | | |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m wmrmoe_ray.offline.crash_kinds", description=__doc__.split("\n")[0]
    )
    p.add_argument("eval_dirs", nargs="+", help="wmrmoe eval outputs recorded with --record-trajectories")
    p.add_argument("--lookback", type=int, default=10, help="steps before the collision that decide its kind")
    p.add_argument("--json", default=None, help="also write the result (every collision's row) here")
    args = p.parse_args(argv)
    if args.lookback < 1:
        p.error(f"--lookback {args.lookback}: give 1 or more steps")
    try:
        result = crash_kinds(args.eval_dirs, args.lookback)
    except (FileNotFoundError, ValueError) as exc:
        print(f"crash_kinds: {exc}", file=sys.stderr)
        return 2
    print(markdown(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
