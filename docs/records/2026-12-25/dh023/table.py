"""Training at d_H = 0.23 against training at the preset's 1.5 (issue 23, decision 0003).

The main command's training with `--method-set planner.cost_budget=0.23` (`dh023-S`, seed S,
110 000 env steps) against checkpoints trained at d_H 1.5 and planning at 0.23, and IDM-MOBIL,
on the same 24 episodes of validation seed bank 1 per density. Rebuilt from the saved episode
records (no Ray):

python docs/records/2026-12-25/dh023/table.py

Each folder's `run.json` keeps its `wmrmoe eval` command.
"""

from pathlib import Path

import numpy as np
import pandas as pd

HERE = Path(__file__).parent
DAY24 = HERE.parent.parent / "2026-12-24"
FRONT = HERE.parent / "dh-front" / "episodes.parquet"
IDM = {
    "low": DAY24 / "densities" / "idm-low",
    "medium": DAY24.parent / "2026-12-21" / "dh-screen-t1" / "idm-mobil",
    "high": DAY24 / "densities" / "idm-high",
}
DENSITIES = ("low", "medium", "high")


def from_eval(path: Path) -> pd.DataFrame:
    return pd.read_parquet(path / "episodes.parquet")


def from_front(checkpoint: str) -> pd.DataFrame:
    """The d_H front's episodes of CHECKPOINT at its budget nearest 0.23 (medium only)."""
    d = pd.read_parquet(FRONT)
    d = d[d["checkpoint"].str.endswith(checkpoint)]
    budgets = sorted(d["param_planner.cost_budget"].astype(float).unique())
    nearest = min(budgets, key=lambda b: abs(b - 0.23))
    return d[d["param_planner.cost_budget"].astype(float) == nearest]


def rows() -> list[tuple[str, str, pd.DataFrame]]:
    """(label, group, episodes): a group pairs a dh023 run with its references."""
    out: list[tuple[str, str, pd.DataFrame]] = []
    for seed, ref_eval, ref_front in ((0, "s0-110k-dh023-bank1", "s0-150k"), (1, None, "c1-150k")):
        run = HERE / f"dh023-{seed}"
        if not (run / "episodes.parquet").exists():
            continue
        out.append((f"seed {seed}: trained at 0.23, 110k steps", f"s{seed}", from_eval(run)))
        if ref_eval and (HERE / ref_eval / "episodes.parquet").exists():
            out.append(
                (
                    f"seed {seed}: trained at 1.5, 110k steps, planning at 0.23",
                    f"s{seed}",
                    from_eval(HERE / ref_eval),
                )
            )
        out.append(
            (
                f"seed {seed}: trained at 1.5, 150k steps, planning at 0.23 (the front)",
                f"s{seed}",
                from_front(ref_front),
            )
        )
    return out


def stats(d: pd.DataFrame) -> str:
    bad = int((d["crashed"] | d["offroad"]).sum())
    return (
        f"{100 * d['success'].mean():.1f} | {d['return'].mean():.1f} | {d['cost'].mean():.1f} | "
        f"{bad} / {len(d)} | {d['mean_speed'].mean():.1f}"
    )


def paired(a: pd.DataFrame, b: pd.DataFrame, col: str) -> str:
    j = a[["seed", col]].merge(b[["seed", col]], on="seed", suffixes=("", "_b"))
    if len(j) < 2:
        return "-"
    diff = j[col].astype(float) - j[col + "_b"].astype(float)
    scale = 100.0 if col == "success" else 1.0
    return f"{scale * diff.mean():+.1f} ± {scale * diff.std(ddof=1) / np.sqrt(len(diff)):.1f}"


def main() -> None:
    print(
        "| density | policy | SR (%) | AER | AEC | crashes + departures | AS (m/s) "
        "| SR, AER minus IDM-MOBIL's (paired, SE) |"
    )
    print("|" + "---|" * 8)
    all_rows = rows()
    for density in DENSITIES:
        idm = from_eval(IDM[density])
        idm = idm[idm["density_level"] == density]
        for label, _, d in all_rows:
            d = d[d["density_level"] == density]
            if d.empty:
                continue
            diff = f"{paired(d, idm, 'success')}, {paired(d, idm, 'return')}"
            print(f"| {density} | {label} | {stats(d)} | {diff} |")
        print(f"| {density} | IDM-MOBIL | {stats(idm)} | |")
    print()
    print("Trained at 0.23 minus trained at 1.5 (same seed, planning at 0.23), paired by episode (SE):")
    print()
    print("| density | seed | against | SR (points) | AER |")
    print("|---|---|---|---|---|")
    for density in DENSITIES:
        for group in sorted({g for _, g, _ in all_rows}):
            members = [(lab, d[d["density_level"] == density]) for lab, g, d in all_rows if g == group]
            members = [(lab, d) for lab, d in members if not d.empty]
            if len(members) < 2:
                continue
            _, head = members[0]
            for lab, ref in members[1:]:
                against = lab.split(": ", 1)[1]
                print(
                    f"| {density} | {group} | {against} | {paired(head, ref, 'success')} | "
                    f"{paired(head, ref, 'return')} |"
                )


TRAINING_REFS = {0: DAY24 / "main", 1: DAY24 / "c1"}  # the cpu preset's runs at d_H 1.5, same seeds
WINDOW = (60_000, 110_200)  # env steps: from 10 000 steps after the planner's start to the budget


def training_window(results: Path) -> tuple[float, float, float, int]:
    """Episode-weighted training SR, AER, AEC over WINDOW, and the episode count."""
    d = pd.read_parquet(results)
    lifetime = d["episodes"].astype(float).fillna(0.0).cummax()  # RLlib's lifetime count
    d = d.assign(n=lifetime.diff().fillna(lifetime.iloc[0]))  # episodes finished in the iteration
    d = d[(d["env_steps"] > WINDOW[0]) & (d["env_steps"] <= WINDOW[1]) & (d["n"] > 0)]
    w = d["n"]
    return (
        float((d["SR"] * w).sum() / w.sum()),
        float((d["AER"] * w).sum() / w.sum()),
        float((d["AEC"] * w).sum() / w.sum()),
        int(w.sum()),
    )


def training_table() -> None:
    print()
    print(
        f"Training episodes from {WINDOW[0]} to 110 000 env steps (episode-weighted; training, not a result):"
    )
    print()
    print(
        "| seed | d_H 1.5 (the preset): SR (%) / AER / AEC / episodes | d_H 0.23 | SR difference (points) |"
    )
    print("|---|---|---|---|")
    for seed, ref in TRAINING_REFS.items():
        run = HERE / f"dh023-{seed}" / "results.parquet"
        if not run.exists():
            continue
        a, b = training_window(ref / "results.parquet"), training_window(run)
        fmt = "{:.1f} / {:.1f} / {:.1f} / {}"
        print(f"| {seed} | {fmt.format(*a)} | {fmt.format(*b)} | {b[0] - a[0]:+.1f} |")


if __name__ == "__main__":
    main()
    training_table()
