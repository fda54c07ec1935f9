"""Rebuild the re-scored-choice screen of docs/TRAINING.md from the saved episode records.

python docs/records/2026-12-22/screen-t2/table.py

runs/t2's final checkpoint, validation seed bank 1, 24 medium episodes: as trained, and with the
planner's re-scored choice (`planner.rescore_samples`, `planner.rescore_cost`), at the preset's
budget 1.5, and its planner-start snapshot as trained; IDM-MOBIL and
runs/t1 at d_H = 0.75 on the same seeds from docs/records/2026-12-21/dh-screen-t1/.
"""

from pathlib import Path

import numpy as np
import pandas as pd

HERE = Path(__file__).parent
T1 = HERE.parent.parent / "2026-12-21" / "dh-screen-t1"
RUNS = [
    ("t2, as trained (d_H 0.75)", HERE / "dh0.75"),
    ("t2, re-scored: S = 16, mean cost", HERE / "mean16"),
    ("t2, re-scored: S = 8, max cost", HERE / "max8"),
    ("t2, d_H 1.5 (the preset's)", HERE / "dh1.5"),
    ("t2's planner-start snapshot (48 208 steps, d_H 0.75)", HERE / "start"),
    ("t1, d_H 0.75 (2026-12-21)", T1 / "dh0.75"),
    ("IDM-MOBIL", T1 / "idm-mobil"),
]


def load(path: Path) -> pd.DataFrame:
    return pd.read_parquet(path / "episodes.parquet").set_index("seed").sort_index()


def paired(a: pd.Series, b: pd.Series) -> str:
    d = a.astype(float) - b.astype(float)
    return f"{d.mean():+.1f} +- {d.std(ddof=1) / np.sqrt(len(d)):.1f}"


def main() -> None:
    ref, idm = load(RUNS[0][1]), load(RUNS[-1][1])
    head = ["policy", "SR (%)", "AER", "AEC", "crashes", "AS (m/s)", "AER - as trained", "AER - IDM-MOBIL's"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for label, path in RUNS:
        if not (path / "episodes.parquet").exists():
            print(f"| {label} | (not run) |" + " |" * (len(head) - 2))
            continue
        df = load(path)
        assert list(df.index) == list(ref.index), label  # the same seeds
        print(
            f"| {label} | {100 * df.success.mean():.1f} | {df['return'].mean():.1f} | {df.cost.mean():.1f} | "
            f"{int(df.crashed.sum())} | {df.mean_speed.mean():.1f} | {paired(df['return'], ref['return'])} | "
            f"{paired(df['return'], idm['return'])} |"
        )


if __name__ == "__main__":
    main()
