"""Rebuild the collision-step tables of docs/WORLD_MODEL.md from the saved wm-check records.

python docs/records/2026-12-22/crash-steps/table.py

Every row is `wmrmoe wm-check --model MODEL --heldout runs/wmc-t2-85k-plan/heldout.parquet
--gamma-c 1.0 --horizon 15 --collision-window 10` (records `wmj-*`): the same 50 episodes of
runs/t2's planner (85 168 env steps, validation bank 1, medium density, 23 collisions; their
checkpoint-mode check in `heldout-t2-85k/`). The fresh models are `wmrmoe wm-finetune --policy
runs/t2 --fresh --updates N [--set ...]` on t2's own replay (85 282 rows, 547 collision rows;
`finetune-*/results.json`).
"""

import json
from pathlib import Path

HERE = Path(__file__).parent
ROWS = [
    ("runs/t2's own world model (85 168 env steps, w_c+ = 10)", "wmj-t2-85k"),
    ("runs/t3's own world model (t2's training with w_c+ = 100, 85 000 env steps)", "wmj-t3-85k"),
    ("fresh, 3 000 updates, w_c+ = 10 (t2's settings)", "wmj-normalised-3000"),
    ("fresh, 6 000 updates, w_c+ = 10", "wmj-normalised-6000"),
    ("fresh, 3 000 updates, w_c+ = 10, obs_units physical", "wmj-physical-3000"),
    ("fresh, 6 000 updates, w_c+ = 10, obs_units physical", "wmj-physical-6000"),
    ("fresh, 3 000 updates, w_c+ = 10, fine-tune seed 1", "wmj-normalised-s1-3000"),
    ("fresh, 3 000 updates, w_c+ = 100", "wmj-pw100-3000"),
    ("fresh, 3 000 updates, w_c+ = 100, fine-tune seed 1", "wmj-pw100-s1-3000"),
    ("fresh, 3 000 updates, w_c+ = 1 000", "wmj-pw1000-3000"),
    ("fresh, 3 000 updates, w_c+ = 100, obs_units physical", "wmj-phys-pw100-3000"),
]


def main() -> None:
    head = [
        "world model",
        "collision step: predicted cost (posterior)",
        "elsewhere",
        "AUROC, step is a collision (posterior / prior 1 step)",
        "AUROC, collision within 15 [95 %]",
        "Spearman, 15-step cost",
        "recon nb0 dx (m)",
    ]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for label, folder in ROWS:
        path = HERE / folder / "results.json"
        if not path.exists():
            print(f"| {label} | (not run) |" + " |" * (len(head) - 2))
            continue
        ev = json.loads(path.read_text())["evaluation"]
        cs, wm, ci = ev["crash_steps"], ev["world_model"], ev["bootstrap_95"]
        lo, hi = ci["world_model/auroc_collision"]
        print(
            f"| {label} | {cs['posterior']['predicted_at_collisions']:.2f} | "
            f"{cs['posterior']['predicted_elsewhere']:.3f} | "
            f"{cs['posterior']['auroc']:.3f} / {cs['prior_1']['auroc']:.3f} | "
            f"{wm['auroc_collision']:.3f} [{lo:.3f}, {hi:.3f}] | {wm['spearman']:.3f} | "
            f"{ev['decode_errors']['err/model/k0/nb0_dx_m']:.1f} |"
        )
    real = json.loads((HERE / ROWS[0][1] / "results.json").read_text())["evaluation"]["crash_steps"]
    n, c = real["collision_steps"], real["realised_cost_at_collisions"]
    print(f"\nrealised cost at the {n} collision steps: {c:.2f}")


if __name__ == "__main__":
    main()
