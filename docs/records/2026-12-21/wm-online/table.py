"""Rebuild the table of docs/WORLD_MODEL.md "The planner's own data teaches the model" from the records.

python docs/records/2026-12-21/wm-online/table.py

Each record ``RUN-STEPS-on-EPISODES/`` is ``wmrmoe wm-check --data D --model runs/RUN/snapshots/STEPS``
on one fixed set of planner episodes (README.md here).
"""

import json
from pathlib import Path

HERE = Path(__file__).parent
EPISODES = ("48k-planner", "88k-planner")
RUNS = ("soak2", "r1", "w1")  # row order: today's settings first


def load() -> dict[str, dict[str, dict]]:
    """``{model: {episodes: evaluation}}`` of every record here."""
    out: dict[str, dict[str, dict]] = {}
    paths = HERE.glob("*-on-*/results.json")
    for path in sorted(paths, key=lambda p: (RUNS.index(p.parent.name.split("-")[0]), p.parent.name)):
        model, episodes = path.parent.name.split("-on-")
        out.setdefault(model, {})[episodes] = json.loads(path.read_text())["evaluation"]
    return out


def cell(ev: dict | None, key: str) -> str:
    if ev is None:
        return "-"
    lo, hi = ev["bootstrap_95"][f"{key}/auroc_collision"]
    return f"{ev[key]['auroc_collision']:.3f} [{lo:.3f}, {hi:.3f}] / {ev[key]['spearman']:.2f}"


def recon_dx(ev: dict | None) -> str:
    return "-" if ev is None else f"{ev['decode_errors']['err/model/k0/nb0_dx_m']:.1f}"


def rows() -> list[str]:
    head = "| world model (run, env steps) | " + " | ".join(f"on the {e} episodes" for e in EPISODES)
    head += " | recon nb0 dx (m), " + " / ".join(EPISODES) + " |"
    lines = [head, "|---" * (2 + len(EPISODES)) + "|"]
    records = load()
    for model, by_ep in records.items():
        run, steps = model.rsplit("-", 1)
        lines.append(
            f"| {run}, {int(steps):,} | "
            + " | ".join(cell(by_ep.get(e), "world_model") for e in EPISODES)
            + " | "
            + " / ".join(recon_dx(by_ep.get(e)) for e in EPISODES)
            + " |"
        )
    any_model = next(iter(records.values()))
    lines.append(
        "| constant velocity | "
        + " | ".join(cell(any_model.get(e), "constant_velocity") for e in EPISODES)
        + " | 0 |"
    )
    return lines


if __name__ == "__main__":
    print("\n".join(rows()))
