"""Rebuild the tables of docs/WORLD_MODEL.md "What the latent holds" from the records here.

python docs/records/2026-12-21/wm-latent/table.py
"""

import json
from pathlib import Path

HERE = Path(__file__).parent
ROWS = [
    ("r1", "the `cpu` widths as trained today (w_o 1, lr 3e-4, 8 x 8 latents)"),
    ("r10", "w_o = 10"),
    ("r100", "w_o = 100"),
    ("r1000", "w_o = 1 000 (gradient clip 1 000)"),
    ("kl01", "w_o = 10, beta_dyn 0.05, beta_rep 0.01"),
    ("c16x16", "16 x 16 latents"),
    ("c32x16", "32 x 16 latents (the `paper` preset's)"),
    ("r1lr", "lr 1e-3"),
    ("u10k", "10 000 updates"),
    ("r100lr", "w_o = 100, lr 1e-3"),
    ("r100lr-u10k", "w_o = 100, lr 1e-3, 10 000 updates"),
]


def evaluations(base: Path):
    """``(label, evaluation)`` of every row whose record exists under ``base``, in ROWS order."""
    for key, label in ROWS:
        p = base / key / "results.json"
        if p.exists():
            yield label, json.loads(p.read_text())["evaluation"]


def variants() -> list[str]:
    head = (
        "| variant | Spearman | AUROC, collision within 15 | recon ego y (m) | recon nb0 dx (m) "
        "| k = 5 nb0 dx (m) | k = 15 nb0 dx (m) |"
    )
    lines = [head, "|---" * 7 + "|"]
    for label, ev in evaluations(HERE):
        m, e = ev["world_model"], ev["decode_errors"]
        cells = [m["spearman"], m["auroc_collision"]]
        errs = [e[f"err/model/{k}"] for k in ("k0/ego_y_m", "k0/nb0_dx_m", "k5/nb0_dx_m", "k15/nb0_dx_m")]
        lines.append(
            f"| {label} | "
            + " | ".join(f"{x:.3f}" for x in cells)
            + " | "
            + " | ".join(f"{x:.2f}" for x in errs)
            + " |"
        )
    ev = json.loads((HERE / "r1" / "results.json").read_text())["evaluation"]
    c, e = ev["constant_velocity"], ev["decode_errors"]
    lines.append(
        f"| constant velocity (from o_t) | {c['spearman']:.3f} | {c['auroc_collision']:.3f} | 0 | 0 "
        f"| {e['err/cv/k5/nb0_dx_m']:.2f} | {e['err/cv/k15/nb0_dx_m']:.2f} |"
    )
    return lines


def probes() -> list[str]:
    keys = [k for k, _ in ROWS if (HERE / k / "probe.json").exists()]
    first = json.loads((HERE / keys[0] / "probe.json").read_text())["probes"]
    lines = [
        "| decoder input | " + " | ".join(f"`{k}`: ego y / nb0 dx (m)" for k in keys) + " |",
        "|---" * (1 + len(keys)) + "|",
    ]
    data = {k: json.loads((HERE / k / "probe.json").read_text())["probes"] for k in keys}
    for part in first:
        lines.append(
            f"| {part} | "
            + " | ".join(f"{data[k][part]['ego_y_m']:.2f} / {data[k][part]['nb0_dx_m']:.2f}" for k in keys)
            + " |"
        )
    return lines


def on_planner_states() -> list[str]:
    """The offline models judged on the held-out episodes of a checkpoint's own planner."""
    base = HERE / "on-planner-states"
    head = (
        "| model (trained offline on the collect data) | Spearman | AUROC, collision within 15 [95 %] "
        "| mean predicted / realised 15-step cost | recon ego vx (m/s) | recon nb0 dx (m) |"
    )
    lines = [head, "|---" * 6 + "|"]
    for label, ev in evaluations(base):
        m, e, ci = ev["world_model"], ev["decode_errors"], ev["bootstrap_95"]["world_model/auroc_collision"]
        lines.append(
            f"| {label} | {m['spearman']:.3f} | {m['auroc_collision']:.3f} [{ci[0]:.3f}, {ci[1]:.3f}] "
            f"| {m['predicted_discounted_cost_mean']:.2f} / {ev['real_discounted_cost_mean']:.2f} "
            f"| {e['err/model/k0/ego_vx_mps']:.2f} | {e['err/model/k0/nb0_dx_m']:.2f} |"
        )
    c = json.loads((base / "r1" / "results.json").read_text())["evaluation"]["constant_velocity"]
    lines.append(f"| constant velocity | {c['spearman']:.3f} | {c['auroc_collision']:.3f} | | | |")
    return lines


if __name__ == "__main__":
    print("\n".join(variants()))
    print()
    print("\n".join(probes()))
    print()
    print("\n".join(on_planner_states()))
