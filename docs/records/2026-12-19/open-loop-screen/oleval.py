import sys, json, pathlib, torch
from wmrmoe_ray.core.strict_config import from_mapping
from wmrmoe_ray.core.world_model import RSSMWorldModel, WorldModelConfig
from wmrmoe_ray.envs.config import CMDPConfig
from wmrmoe_ray.offline import wm_check as W
torch.set_num_threads(1)
name, data = sys.argv[1], sys.argv[2]
ck = torch.load(f"runs/olexp-{name}.pt", weights_only=True)
wm = RSSMWorldModel(from_mapping(WorldModelConfig, ck["config"])); wm.load_state_dict(ck["state_dict"]); wm.eval()
eps = W.episodes_from_table(pathlib.Path(data))
pr = W.predict_heldout(wm, eps, 15, 1.0, 8, 1, 0, CMDPConfig(), False, 10)
lab = pr["real"]["collision_window"]
f = W.risk_figures(pr["world_model"]["dc"], pr["real"]["dc"], lab)
print(name, data, "pos", int(lab.sum()), "AUROC %.3f ratio %.2f spearman %.3f" % (f["auroc_collision_window"], f["pre_collision_ratio"], f["spearman"]))
