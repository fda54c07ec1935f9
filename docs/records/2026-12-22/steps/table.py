"""The method alone (no safety layer) after more training steps: checkpoints of the ratio-256 runs
(docs/decisions/0011) on the same 24 medium episodes of validation seed bank 1 at d_H = 0.75,
beside IDM-MOBIL on those seeds; rebuilt from the saved episode records.

python docs/records/2026-12-22/steps/table.py

Each row's command: `wmrmoe eval --policy runs/RUN/snapshots/STEPS --density medium --episodes 24
--seed-bank 1 --workers 2 --policy-option planner.cost_budget=0.75` (its `run.json` keeps it).
The 110 170-step rows are the runs' final checkpoints of that budget (docs/records/2026-12-22/
ratio256-seeds/ and docs/records/2026-12-21/dh-screen-t1/).
"""

from pathlib import Path

import numpy as np
import pandas as pd

HERE = Path(__file__).parent
DAY0 = HERE.parents[1] / "2026-12-21" / "dh-screen-t1"
SEEDS = HERE.parent / "ratio256-seeds"
# (training seed, run, env steps) -> folder with episodes.parquet
ROWS = {
    (0, "t1", 110_171): DAY0 / "dh0.75",
    (1, "t4", 110_170): SEEDS / "t4" / "dh0.75",
    (1, "t4", 125_066): HERE / "t4" / "0125066",
    (1, "t4", 150_067): HERE / "t4" / "0150067",
}
for folder in sorted(HERE.glob("t5/*")):  # the third seed's checkpoints, where evaluated
    if folder.is_dir() and folder.name.isdigit():
        ROWS[(2, "t5", int(folder.name))] = folder


def load(folder: Path) -> pd.DataFrame:
    return pd.read_parquet(folder / "episodes.parquet").set_index("seed").sort_index()


def main() -> None:
    idm = load(DAY0 / "idm-mobil")
    head = [
        "seed",
        "run",
        "env steps",
        "SR (%)",
        "AER",
        "AEC",
        "crashes",
        "AS (m/s)",
        "AER - IDM-MOBIL's (paired, SE)",
    ]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for (seed, run, steps), folder in sorted(ROWS.items()):
        if not (folder / "episodes.parquet").exists():
            continue
        df = load(folder)
        assert list(df.index) == list(idm.index), folder  # the same episode seeds
        d = df["return"].astype(float) - idm["return"].astype(float)
        print(
            f"| {seed} | {run} | {steps:,} | {100 * df.success.mean():.1f} | {df['return'].mean():.1f} | "
            f"{df.cost.mean():.1f} | {int(df.crashed.sum())} | {df.mean_speed.mean():.1f} | "
            f"{d.mean():+.1f} +- {d.std(ddof=1) / np.sqrt(len(d)):.1f} |"
        )
    print(
        f"| | IDM-MOBIL | | {100 * idm.success.mean():.1f} | {idm['return'].mean():.1f} | "
        f"{idm.cost.mean():.1f} | {int(idm.crashed.sum())} | {idm.mean_speed.mean():.1f} | |"
    )


if __name__ == "__main__":
    main()
