"""Rebuild the tables of docs/WORLD_MODEL.md "Short of updates" from the records here.

python docs/records/2026-12-21/wm-finetune/table.py

Each record ``MODEL-on-EPISODES/`` is ``wmrmoe wm-check --model M --heldout E`` (README.md here):
``MODEL`` is ``soak2-0088163`` (the checkpoint as trained) or ``FINETUNE-UPDATES`` (the model that
``wmrmoe wm-finetune`` wrote in ``FINETUNE/`` after that many more updates).
"""

import json
from pathlib import Path

HERE = Path(__file__).parent
EPISODES = ("48k-planner", "88k-planner")
ORDER = ("soak2", "warm", "cw10", "ol15")  # row order


def load() -> dict[str, dict[str, dict]]:
    out: dict[str, dict[str, dict]] = {}

    def key(p: Path) -> tuple:
        model = p.parent.name.split("-on-")[0]
        name, steps = model.rsplit("-", 1)
        return (ORDER.index(name.split("-")[0]), int(steps))

    for path in sorted(HERE.glob("*-on-*/results.json"), key=key):
        model, episodes = path.parent.name.split("-on-")
        out.setdefault(model, {})[episodes] = json.loads(path.read_text())["evaluation"]
    return out


def spaced(n: int) -> str:
    return f"{n:,}".replace(",", " ")


def label(model: str) -> str:
    name, steps = model.rsplit("-", 1)
    if name == "soak2":
        return f"`runs/soak2/train` checkpoint as trained ({spaced(int(steps))} env steps, 5 510 updates)"
    what = {"warm": "", "cw10": ", cost_weight 10", "ol15": ", open_loop_horizon 15"}[name]
    return f"+ {spaced(int(steps))} updates{what}"


def lead(ev: dict, who: str, bucket: str, field: str = "auroc") -> float:
    return ev["auroc_by_steps_to_collision"][who][bucket][field]


def cell(ev: dict | None, key: str) -> str:
    if ev is None:
        return "-"
    lo, hi = ev["bootstrap_95"][f"{key}/auroc_collision"]
    return f"{ev[key]['auroc_collision']:.3f} [{lo:.3f}, {hi:.3f}] / {ev[key]['spearman']:.2f}"


def main_table(records: dict) -> list[str]:
    head = "| world model | " + " | ".join(f"on the {e} episodes" for e in EPISODES) + " |"
    lines = [head, "|---" * (1 + len(EPISODES)) + "|"]
    for model, by_ep in records.items():
        cells = " | ".join(cell(by_ep.get(e), "world_model") for e in EPISODES)
        lines.append(f"| {label(model)} | {cells} |")
    any_model = next(iter(records.values()))
    cells = " | ".join(cell(any_model.get(e), "constant_velocity") for e in EPISODES)
    lines.append(f"| constant velocity | {cells} |")
    return lines


def lead_table(records: dict, models: tuple[str, ...]) -> list[str]:
    """AUROC by steps to the collision: the named models and constant velocity, both episode sets."""
    any_ev = next(iter(records.values()))[EPISODES[0]]
    buckets = list(any_ev["auroc_by_steps_to_collision"]["world_model"])
    head = "| predictor | " + " | ".join(f"{e}: k = {b}" for e in EPISODES for b in buckets) + " |"
    lines = [head, "|---" * (1 + len(EPISODES) * len(buckets)) + "|"]

    def row(name: str, get) -> str:
        return f"| {name} | " + " | ".join(f"{get(e, b):.3f}" for e in EPISODES for b in buckets) + " |"

    for m in models:
        lines.append(row(label(m), lambda e, b, m=m: lead(records[m][e], "world_model", b)))
    first = records[models[0]]
    lines.append(row("constant velocity", lambda e, b: lead(first[e], "constant_velocity", b)))
    pos = " | ".join(str(lead(first[e], "world_model", b, "positives")) for e in EPISODES for b in buckets)
    lines.append(f"| positives | {pos} |")
    return lines


if __name__ == "__main__":
    recs = load()
    print("\n".join(main_table(recs)))
    print()
    shown = tuple(m for m in ("soak2-0088163", "warm-12000", "ol15-12000") if m in recs)
    print("\n".join(lead_table(recs, shown)))
