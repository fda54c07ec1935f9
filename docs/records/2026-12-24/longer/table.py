"""Seed 1 (`runs/c1`) at 150 172 and 200 041 env steps: the same 24 episodes of validation seed
bank 1 per density at d_H 0.75, the method alone, paired by episode seed. Rebuilt from the saved
episode records:

python docs/records/2026-12-24/longer/table.py

The 200 041-step folders' `run.json` keep their command (`wmrmoe eval --policy runs/c1 --density D
--episodes 24 --seed-bank 1 --workers 2 --no-progress --policy-option planner.cost_budget=0.75`).
"""

from pathlib import Path

import numpy as np
import pandas as pd

HERE = Path(__file__).parent
DAY = HERE.parent
BEFORE = {
    "low": DAY / "densities" / "c1-low",
    "medium": DAY / "c1" / "0150172",
    "high": DAY / "densities" / "c1-high",
}
TARGET_SR = {"low": 100.0, "medium": 97.8, "high": 91.6}  # the paper's Table II, WM-RMoE


def load(path: Path) -> pd.DataFrame:
    return pd.read_parquet(path / "episodes.parquet").set_index("seed").sort_index()


def main() -> None:
    head = [
        "density",
        "SR (%), 150k -> 200k",
        "crashes + departures / 24",
        "AER",
        "AER paired (SE)",
        "AS (m/s)",
    ]
    print("| " + " | ".join([*head, "paper's SR"]) + " |")
    print("|" + "---|" * (len(head) + 1))
    for density, before in BEFORE.items():
        a, b = load(before), load(HERE / f"c1-200k-{density}")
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
            f"{TARGET_SR[density]:.1f}",
        ]
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
