"""Rebuild the d_H screen table of docs/decisions/0003 from the saved episode records.

python docs/records/2026-12-21/dh-screen-t1/table.py
"""

from pathlib import Path

import numpy as np
import pandas as pd

HERE = Path(__file__).parent
RUNS = ["dh1.5", "dh0.75", "dh0.4", "dh0.2", "dh0.1", "idm-mobil"]


def load(name: str) -> pd.DataFrame:
    return pd.read_parquet(HERE / name / "episodes.parquet").set_index("seed").sort_index()


def paired(a: pd.Series, b: pd.Series) -> str:
    d = a.astype(float) - b.astype(float)
    return f"{d.mean():+.1f} +- {d.std(ddof=1) / np.sqrt(len(d)):.1f}"


def main() -> None:
    ref, idm = load("dh1.5"), load("idm-mobil")
    head = ["policy", "SR (%)", "AER", "AEC", "crashes", "AS (m/s)", "AER - d_H 1.5's", "AER - IDM-MOBIL's"]
    print("| " + " | ".join(head) + " |")
    print("|---|---|---|---|---|---|---|---|")
    for name in RUNS:
        df = load(name)
        assert list(df.index) == list(ref.index), name  # the same seeds
        label = "IDM-MOBIL" if name == "idm-mobil" else f"t1, d_H = {name[2:]}"
        print(
            f"| {label} | {100 * df.success.mean():.1f} | {df['return'].mean():.1f} | {df.cost.mean():.1f} | "
            f"{int(df.crashed.sum())} | {df.mean_speed.mean():.1f} | {paired(df['return'], ref['return'])} | "
            f"{paired(df['return'], idm['return'])} |"
        )


if __name__ == "__main__":
    main()
