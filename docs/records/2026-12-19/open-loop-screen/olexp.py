"""Scratch screen: world model trained from scratch on explore data, with / without the open-loop
head loss; checkpoint-mode figures (collision within 10 steps, H 15, gamma_c 1) on held-out sets."""
import json, sys, time
import numpy as np, torch
from wmrmoe_ray.core.config import MethodConfig
from wmrmoe_ray.core.world_model import RSSMWorldModel
from wmrmoe_ray.envs.config import CMDPConfig
from wmrmoe_ray.offline import wm_check as W
import dataclasses

name, updates = sys.argv[1], int(sys.argv[2])
sets = dict(a.split("=") for a in sys.argv[3:])
torch.set_num_threads(1)
cfg = MethodConfig.from_preset("cpu").world_model
cfg = dataclasses.replace(cfg, **{k: type(getattr(cfg, k))(v) for k, v in sets.items()})
train = W.episodes_from_table(__import__("pathlib").Path("runs/wmc-data-40k/train.parquet"))
print(name, cfg, W.episode_stats(train), flush=True)
torch.manual_seed(0)
wm = RSSMWorldModel(cfg)
tr = W.train_world_model(wm, train, updates, None, 0, False)
print(name, "train", {k: v for k, v in tr.items() if k != "history"}, flush=True)
torch.save({"config": dataclasses.asdict(cfg), "state_dict": wm.state_dict()}, f"runs/olexp-{name}.pt")
wm.eval()
out = {"name": name, "sets": sets, "updates": tr["updates"], "wall_s": tr["wall_s"]}
for tag, path in [("explore", "runs/wmc-data-40k/heldout.parquet"), ("plan_g2_bank1", "runs/wmc-g2-plan-bank1/heldout.parquet"), ("plan_g1_bank0", "runs/wmc-g1-48k-plan/heldout.parquet")]:
    try:
        eps = W.episodes_from_table(__import__("pathlib").Path(path))
    except Exception as e:
        print(tag, "missing", e); continue
    pr = W.predict_heldout(wm, eps, 15, 1.0, 8, 1, 0, CMDPConfig(), False, 10)
    lab = pr["real"]["collision_window"]
    out[tag] = {n: W.risk_figures(pr[n]["dc"], pr["real"]["dc"], lab) for n in ("world_model", "constant_velocity")}
    out[tag]["positives"] = int(lab.sum())
    f = out[tag]["world_model"]; c = out[tag]["constant_velocity"]
    print(name, tag, "pos", int(lab.sum()), "AUROC %.3f ratio %.2f | CV %.3f %.2f" % (f["auroc_collision_window"], f["pre_collision_ratio"], c["auroc_collision_window"], c["pre_collision_ratio"]), flush=True)
json.dump(out, open(f"runs/olexp-{name}.json", "w"), indent=1, default=float)
