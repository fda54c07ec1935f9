"""The cost read-out's termination floor (`world_model.termination_cost = 5`) switched on at
evaluation only, on the three ~150 000-step checkpoints of docs/TRAINING.md "Three training seeds
at 150 000 steps", against the same checkpoints as evaluated there (the same 24 episodes of
validation seed bank 1, d_H 0.75). Paired by episode seed. Rebuilt from the saved records:

python docs/records/2026-12-24/termination-floor/table.py

Each folder's `run.json` keeps its command (`wmrmoe eval --policy
docs/records/2026-12-24/checkpoints/CK-150k --density D --episodes 24 --seed-bank 1 --workers 2
--no-progress --policy-option planner.cost_budget=0.75 --policy-option
world_model.termination_cost=5`).
"""

from pathlib import Path

import numpy as np
import pandas as pd

HERE = Path(__file__).parent
DAY = HERE.parent
BEFORE = {
    "s0-medium": DAY / "seeds" / "s0-150k-medium",
    "s0-high": DAY / "seeds" / "s0-150k-high",
    "c1-high": DAY / "densities" / "c1-high",
    "c2-high": DAY / "densities" / "c2-high",
}


def load(path: Path) -> pd.DataFrame:
    return pd.read_parquet(path / "episodes.parquet").set_index("seed").sort_index()


def main() -> None:
    head = ["checkpoint, density", "SR (%)", "crashes / 24", "AER", "AER paired (SE)", "feasible share"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for name, before in BEFORE.items():
        a, b = load(before), load(HERE / name)
        a = a.loc[b.index]
        d = b["return"] - a["return"]
        se = d.std(ddof=1) / np.sqrt(len(d))
        cells = [
            name.replace("-", ", "),
            f"{100 * a.success.mean():.1f} -> {100 * b.success.mean():.1f}",
            f"{int(a.crashed.sum() + a.offroad.sum())} -> {int(b.crashed.sum() + b.offroad.sum())}",
            f"{a['return'].mean():.1f} -> {b['return'].mean():.1f}",
            f"{d.mean():+.1f} ± {se:.1f}",
            f"{a.policy_feasible_frac.mean():.2f} -> {b.policy_feasible_frac.mean():.2f}",
        ]
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
