"""Screen: a world model trained from scratch on collected data, with or without the open-loop head
loss; checkpoint-mode figures (collision within 10 steps, H = 15, gamma_c = 1) on held-out sets.

``python olexp.py NAME UPDATES [KEY=VALUE ...]`` (WorldModelConfig overrides), from the repo root.
"""

import dataclasses
import json
import sys
from pathlib import Path

import torch

from wmrmoe_ray.core.config import MethodConfig
from wmrmoe_ray.core.world_model import RSSMWorldModel
from wmrmoe_ray.envs.config import CMDPConfig
from wmrmoe_ray.offline import wm_check as W

HELDOUT = {
    "explore": "runs/wmc-data-40k/heldout.parquet",
    "plan_g2_bank1": "runs/wmc-g2-plan-bank1/heldout.parquet",
    "plan_g1_bank0": "runs/wmc-g1-48k-plan/heldout.parquet",
}


def main() -> None:
    name, updates = sys.argv[1], int(sys.argv[2])
    sets = dict(a.split("=") for a in sys.argv[3:])
    torch.set_num_threads(1)
    cfg = MethodConfig.from_preset("cpu").world_model
    cfg = dataclasses.replace(cfg, **{k: type(getattr(cfg, k))(v) for k, v in sets.items()})
    train = W.episodes_from_table(Path("runs/wmc-data-40k/train.parquet"))
    print(name, cfg, W.episode_stats(train), flush=True)
    torch.manual_seed(0)
    wm = RSSMWorldModel(cfg)
    tr = W.train_world_model(wm, train, updates, None, 0, False)
    print(name, "train", {k: v for k, v in tr.items() if k != "history"}, flush=True)
    torch.save({"config": dataclasses.asdict(cfg), "state_dict": wm.state_dict()}, f"runs/olexp-{name}.pt")
    wm.eval()
    out = {"name": name, "sets": sets, "updates": tr["updates"], "wall_s": tr["wall_s"]}
    for tag, path in HELDOUT.items():
        if not Path(path).exists():
            print(tag, "missing", path)
            continue
        eps = W.episodes_from_table(Path(path))
        pr = W.predict_heldout(wm, eps, 15, 1.0, 8, 1, 0, CMDPConfig(), False, 10)
        lab = pr["real"]["collision_window"]
        names = ("world_model", "constant_velocity")
        figs = {n: W.risk_figures(pr[n]["dc"], pr["real"]["dc"], lab) for n in names}
        out[tag] = {**figs, "positives": int(lab.sum())}
        f, c = figs["world_model"], figs["constant_velocity"]
        print(
            f"{name} {tag} pos {int(lab.sum())} AUROC {f['auroc_collision_window']:.3f} ratio "
            f"{f['pre_collision_ratio']:.2f} | CV {c['auroc_collision_window']:.3f} "
            f"{c['pre_collision_ratio']:.2f}",
            flush=True,
        )
    Path(f"runs/olexp-{name}.json").write_text(json.dumps(out, indent=1, default=float))


if __name__ == "__main__":
    main()
