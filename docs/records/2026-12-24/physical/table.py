"""`world_model.obs_units = "physical"` in training: `runs/p1`, the `cpu` preset's training with
`--method-set world_model.obs_units=physical` and seed 1, against `runs/c1` (the preset as is,
seed 1) at ~150 000 env steps, on the same 24 episodes of validation seed bank 1 per density at
d_H 0.75, the method alone, paired by episode seed. Rebuilt from the saved episode records:

python docs/records/2026-12-24/physical/table.py

Each p1 folder's `run.json` keeps its command (`wmrmoe eval --policy runs/p1 --density D
--episodes 24 --seed-bank 1 --workers 2 --no-progress --policy-option planner.cost_budget=0.75`).
"""

from pathlib import Path

import numpy as np
import pandas as pd

HERE = Path(__file__).parent
DAY = HERE.parent
C1 = {
    "low": DAY / "densities" / "c1-low",
    "medium": DAY / "c1" / "0150172",
    "high": DAY / "densities" / "c1-high",
}


def load(path: Path) -> pd.DataFrame:
    return pd.read_parquet(path / "episodes.parquet").set_index("seed").sort_index()


def main() -> None:
    head = ["density", "SR (%), c1 -> p1", "crashes + departures / 24", "AER", "AER p1 - c1 (paired, SE)"]
    print("| " + " | ".join([*head, "AS (m/s)"]) + " |")
    print("|" + "---|" * (len(head) + 1))
    for density, before in C1.items():
        a, b = load(before), load(HERE / f"p1-{density}")
        a = a.loc[b.index]
        d = b["return"] - a["return"]
        se = d.std(ddof=1) / np.sqrt(len(d))
        cells = [
            density,
            f"{100 * a.success.mean():.1f} -> {100 * b.success.mean():.1f}",
            f"{int(a.crashed.sum() + a.offroad.sum())} -> {int(b.crashed.sum() + b.offroad.sum())}",
            f"{a['return'].mean():.1f} -> {b['return'].mean():.1f}",
            f"{d.mean():+.1f} ± {se:.1f}",
            f"{a.mean_speed.mean():.1f} -> {b.mean_speed.mean():.1f}",
        ]
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
