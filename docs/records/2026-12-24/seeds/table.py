"""The `cpu` preset (the main command's training, no safety layer) on three training seeds at
~150 000 env steps: seed 0 is the main command's run (`runs/wmrmoe`, 110 000 steps) resumed to
150 000 (`runs/s0`), seeds 1 and 2 are `runs/c1` and `runs/c2` (trained to 150 000 in one go).
The method alone on the same 24 episodes of validation seed bank 1 per density at d_H = 0.75,
beside IDM-MOBIL on those seeds; per seed, then the mean +- std over the three seeds. Rebuilt
from the saved episode records:

python docs/records/2026-12-24/seeds/table.py

Each folder's `run.json` keeps its command (`wmrmoe eval --policy P --density D --episodes 24
--seed-bank 1 --workers 2 --no-progress --policy-option planner.cost_budget=0.75`).
"""

from pathlib import Path

import numpy as np
import pandas as pd

DAY = Path(__file__).parent.parent
IDM = {
    "low": DAY / "densities" / "idm-low",
    "medium": DAY.parent / "2026-12-21" / "dh-screen-t1" / "idm-mobil",
    "high": DAY / "densities" / "idm-high",
}
TARGET_SR = {"low": 100.0, "medium": 97.8, "high": 91.6}  # the paper's Table II, WM-RMoE


def folder(seed: int, density: str) -> Path:
    if seed == 0:
        return Path(__file__).parent / f"s0-150k-{density}"
    run = f"c{seed}"
    if density == "medium":
        return next(p for p in sorted((DAY / run).glob("0*")) if int(p.name) >= 150_000)
    return DAY / "densities" / f"{run}-{density}"


def load(path: Path) -> pd.DataFrame:
    return pd.read_parquet(path / "episodes.parquet").set_index("seed").sort_index()


def line(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def main() -> None:
    print(
        line(
            [
                "density",
                "training seed",
                "SR (%)",
                "AER",
                "AEC",
                "crashes / 24",
                "AS (m/s)",
                "AER - IDM-MOBIL's (paired, SE)",
            ]
        )
    )
    print("|" + "---|" * 8)
    summary = []
    for density in ("low", "medium", "high"):
        idm = load(IDM[density])
        per_seed = []
        for seed in (0, 1, 2):
            df = load(folder(seed, density))
            assert list(df.index) == list(idm.index)  # the same episode seeds
            d = df["return"].astype(float) - idm["return"].astype(float)
            se = d.std(ddof=1) / np.sqrt(len(d))
            sr, aer, aec = 100 * df.success.mean(), df["return"].mean(), df.cost.mean()
            per_seed.append((sr, aer, aec, d.mean()))
            cells = [
                f"{sr:.1f}",
                f"{aer:.1f}",
                f"{aec:.1f}",
                str(int(df.crashed.sum())),
                f"{df.mean_speed.mean():.1f}",
            ]
            print(line([density, str(seed), *cells, f"{d.mean():+.1f} +- {se:.1f}"]))
        idm_cells = [
            f"{100 * idm.success.mean():.1f}",
            f"{idm['return'].mean():.1f}",
            f"{idm.cost.mean():.1f}",
        ]
        print(
            line(
                [
                    density,
                    "IDM-MOBIL",
                    *idm_cells,
                    str(int(idm.crashed.sum())),
                    f"{idm.mean_speed.mean():.1f}",
                    "",
                ]
            )
        )
        summary.append((density, np.array(per_seed)))
    print("\nMean +- std over the three training seeds (population std, as the sweep tables):\n")
    print(
        line(
            [
                "density",
                "SR (%)",
                "paper's SR",
                "AER",
                "AEC",
                "AER - IDM-MOBIL's, paired",
                "seeds above IDM-MOBIL",
            ]
        )
    )
    print("|" + "---|" * 7)
    for density, a in summary:
        m, s = a.mean(0), a.std(0)
        above = int((a[:, 3] > 0).sum())
        print(
            line(
                [
                    density,
                    f"{m[0]:.1f} +- {s[0]:.1f}",
                    f"{TARGET_SR[density]:.1f}",
                    f"{m[1]:.1f} +- {s[1]:.1f}",
                    f"{m[2]:.1f} +- {s[2]:.1f}",
                    f"{m[3]:+.1f} +- {s[3]:.1f}",
                    f"{above} / 3",
                ]
            )
        )


if __name__ == "__main__":
    main()
