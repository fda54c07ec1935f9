"""Three training seeds of `--method-set training.planner_training_ratio=256` (docs/decisions/0011),
each evaluated without the safety layer on the same 24 medium episodes of validation seed bank 1,
beside IDM-MOBIL on those seeds; rebuilt from the saved episode records.

python docs/records/2026-12-22/ratio256-seeds/table.py

Seed 0 is `runs/t1` (2026-12-21, its records in docs/records/2026-12-21/dh-screen-t1/); seeds 1
and 2 are `runs/t4` and `runs/t5` (2026-12-22, records in this folder).
"""

from pathlib import Path

import numpy as np
import pandas as pd

HERE = Path(__file__).parent
T1 = HERE.parents[1] / "2026-12-21" / "dh-screen-t1"
RUNS = {0: T1, 1: HERE / "t4", 2: HERE / "t5"}
BUDGETS = ("dh0.75", "dh1.5")


def load(folder: Path) -> pd.DataFrame:
    return pd.read_parquet(folder / "episodes.parquet").set_index("seed").sort_index()


def row(label: str, df: pd.DataFrame, idm: pd.DataFrame) -> tuple[str, dict[str, float]]:
    assert list(df.index) == list(idm.index), label  # the same episode seeds
    d = df["return"].astype(float) - idm["return"].astype(float)
    fig = {
        "SR": 100 * df.success.mean(),
        "AER": df["return"].mean(),
        "AEC": df.cost.mean(),
        "AS": df.mean_speed.mean(),
        "dAER": d.mean(),
    }
    text = (
        f"| {label} | {fig['SR']:.1f} | {fig['AER']:.1f} | {fig['AEC']:.1f} | {int(df.crashed.sum())} | "
        f"{fig['AS']:.1f} | {d.mean():+.1f} +- {d.std(ddof=1) / np.sqrt(len(d)):.1f} |"
    )
    return text, fig


def main() -> None:
    idm = load(T1 / "idm-mobil")
    head = ["policy", "SR (%)", "AER", "AEC", "crashes", "AS (m/s)", "AER - IDM-MOBIL's (paired, SE)"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for budget in BUDGETS:
        figs = []
        for seed, folder in RUNS.items():
            if not (folder / budget / "episodes.parquet").exists():
                print(f"| seed {seed}, d_H = {budget[2:]} | (not evaluated) |||||| ")
                continue
            text, fig = row(f"seed {seed}, d_H = {budget[2:]}", load(folder / budget), idm)
            print(text)
            figs.append(fig)
        if len(figs) > 1:
            keys = ("SR", "AER", "AEC", "AS", "dAER")
            mean = {k: np.mean([f[k] for f in figs]) for k in keys}
            std = {k: np.std([f[k] for f in figs], ddof=1) for k in keys}
            print(
                f"| **mean +- std over {len(figs)} seeds, d_H = {budget[2:]}** | "
                f"{mean['SR']:.1f} +- {std['SR']:.1f} | "
                f"{mean['AER']:.1f} +- {std['AER']:.1f} | {mean['AEC']:.1f} +- {std['AEC']:.1f} | | "
                f"{mean['AS']:.1f} +- {std['AS']:.1f} | {mean['dAER']:+.1f} +- {std['dAER']:.1f} |"
            )
    text, _ = row("IDM-MOBIL", idm, idm)
    print(text)


if __name__ == "__main__":
    main()
