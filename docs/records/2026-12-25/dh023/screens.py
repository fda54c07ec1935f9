"""Two evaluation-only screens of dh023-0 (seed 0, trained at d_H 0.23) against dh023-0 as trained,
on the same 24 episodes of validation seed bank 1 per density (low, medium): what the executed
action's step-to-step change (the comfort term) comes from. Rebuilt from the saved episode records
(no Ray):

python docs/records/2026-12-25/dh023/screens.py

Each folder's `run.json` keeps its `wmrmoe eval` command (`screen-spread`: `--policy-option
planner.memory_perturb_std=0.03 --policy-option planner.min_std=0.02`; `screen-topcomp`:
`--policy-option planner.execute=top_component`).
"""

from pathlib import Path

import pandas as pd
from table import paired  # the paired difference (SE) of table.py beside this file

HERE = Path(__file__).parent
SCREENS = {
    "spread": "sampling spread 0.03 / 0.02 (memory_perturb_std / min_std, from 0.1 / 0.05)",
    "topcomp": "executing the heaviest component's mean (execute = top_component)",
}


def main() -> None:
    base = pd.read_parquet(HERE / "dh023-0" / "episodes.parquet")
    cols = ["density", "policy", "SR (%)", "AER", "AEC", "comfort per step", "efficiency per step"]
    cols += ["SR minus as trained (points)", "AER minus as trained"]
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for level in ("low", "medium"):
        b = base[base["density_level"] == level].sort_values("seed")
        rows = [("as trained (best plan, spread 0.1 / 0.05)", b, None)]
        for name, label in SCREENS.items():
            s = pd.read_parquet(HERE / f"screen-{name}" / "episodes.parquet")
            s = s[s["density_level"] == level].sort_values("seed")
            assert list(s["seed"]) == list(b["seed"]), "the screens ran the same episodes"
            rows.append((label, s, b))
        for label, d, ref in rows:
            sr_d = "" if ref is None else paired(d, ref, "success")
            aer_d = "" if ref is None else paired(d, ref, "return")
            print(
                f"| {level} | {label} | {100 * d['success'].mean():.1f} | {d['return'].mean():.1f} | "
                f"{d['cost'].mean():.1f} | {(d['return_comf'] / d['steps']).mean():.3f} | "
                f"{(d['return_effi'] / d['steps']).mean():.3f} | {sr_d} | {aer_d} |"
            )


if __name__ == "__main__":
    main()
