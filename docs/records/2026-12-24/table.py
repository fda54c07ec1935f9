"""The learner's update ratio after the planner's start, paired by training seed: the `cpu` preset
as it is (`runs/c1`, `runs/c2`: training_ratio 64 throughout) against the same training with
`--method-set training.planner_training_ratio=256` (`runs/t4`, `runs/t5`; docs/decisions/0011),
the method alone (no safety layer) on the same 24 episodes of validation seed bank 1 at
d_H = 0.75, beside IDM-MOBIL on those seeds; and the ~150 000-step checkpoints at low and high
density on 24 episodes each of the same bank. Rebuilt from the saved episode records:

python docs/records/2026-12-24/table.py

Each folder's `run.json` keeps its command (`wmrmoe eval --policy P --density D --episodes 24
--seed-bank 1 --workers 2 --policy-option planner.cost_budget=0.75 --policy-option
planner.kernel=native`).
"""

from pathlib import Path

import numpy as np
import pandas as pd

HERE = Path(__file__).parent
DAY2 = HERE.parent / "2026-12-22"
IDM_MEDIUM = HERE.parent / "2026-12-21" / "dh-screen-t1" / "idm-mobil"
RATIO = {1: "t4", 2: "t5"}  # training seed -> the ratio-256 run
PLAIN = {1: "c1", 2: "c2"}  # training seed -> the preset's run
HEAD = ["SR (%)", "AER", "AEC", "crashes / 24", "AS (m/s)", "AER - IDM-MOBIL's (paired, SE)"]


def load(folder: Path) -> pd.DataFrame | None:
    f = folder / "episodes.parquet"
    return pd.read_parquet(f).set_index("seed").sort_index() if f.exists() else None


def medium_rows() -> dict[tuple[int, str, int], pd.DataFrame]:
    rows = {(1, "t4", 110_170): load(DAY2 / "ratio256-seeds" / "t4" / "dh0.75")}
    for seed, run in RATIO.items():
        for folder in sorted((DAY2 / "steps" / run).glob("0*")):
            rows[(seed, run, int(folder.name))] = load(folder)
    for seed, run in PLAIN.items():
        for folder in sorted((HERE / run).glob("0*")):
            rows[(seed, run, int(folder.name))] = load(folder)
    return {k: v for k, v in rows.items() if v is not None}


def line(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def cells(df: pd.DataFrame) -> list[str]:
    return [
        f"{100 * df.success.mean():.1f}",
        f"{df['return'].mean():.1f}",
        f"{df.cost.mean():.1f}",
        str(int(df.crashed.sum())),
        f"{df.mean_speed.mean():.1f}",
    ]


def paired(a: pd.DataFrame, b: pd.DataFrame) -> str:
    assert list(a.index) == list(b.index)  # the same episode seeds
    d = a["return"].astype(float) - b["return"].astype(float)
    return f"{d.mean():+.1f} +- {d.std(ddof=1) / np.sqrt(len(d)):.1f}"


def header(first: list[str]) -> None:
    print(line([*first, *HEAD]))
    print("|" + "---|" * (len(first) + len(HEAD)))


def medium() -> None:
    idm = load(IDM_MEDIUM)
    assert idm is not None
    print("Medium density:\n")
    header(["training seed", "run", "ratio after start", "env steps"])
    rows = medium_rows()
    for (seed, run, steps), df in sorted(rows.items()):
        ratio = "256" if run in RATIO.values() else "64 (preset)"
        print(line([str(seed), run, ratio, f"{steps:,}", *cells(df), paired(df, idm)]))
    print(line(["", "IDM-MOBIL", "", "", *cells(idm), ""]))
    print("\nPaired by training seed and episode (ratio 256 minus preset):\n")
    for mark in (125_000, 150_000):
        for seed in RATIO:
            a = [v for (s, r, n), v in rows.items() if (s, r) == (seed, RATIO[seed]) and 0 <= n - mark < 999]
            b = [v for (s, r, n), v in rows.items() if (s, r) == (seed, PLAIN[seed]) and 0 <= n - mark < 999]
            if a and b:
                wins = f"successes {int(a[0].success.sum())} against {int(b[0].success.sum())} of 24"
                print(f"- ~{mark:,} steps, seed {seed}: AER {paired(a[0], b[0])} (SE), {wins}")


def densities() -> None:
    for density in ("low", "high"):
        idm = load(HERE / "densities" / f"idm-{density}")
        if idm is None:
            continue
        print(f"\n{density.capitalize()} density (checkpoints at ~150 000 steps):\n")
        header(["training seed", "run", "ratio after start"])
        for seed, run, ratio in [(1, "t4", "256"), (2, "t5", "256"), (1, "c1", "64"), (2, "c2", "64")]:
            df = load(HERE / "densities" / f"{run}-{density}")
            if df is not None:
                print(line([str(seed), run, ratio, *cells(df), paired(df, idm)]))
        print(line(["", "IDM-MOBIL", "", *cells(idm), ""]))


if __name__ == "__main__":
    medium()
    densities()
