"""``python oleval.py NAME HELDOUT.parquet``: the screen's model ``runs/olexp-NAME.pt`` judged on
other held-out episodes (checkpoint-mode figures, as olexp.py)."""

import sys
from pathlib import Path

import torch

from wmrmoe_ray.core.strict_config import from_mapping
from wmrmoe_ray.core.world_model import RSSMWorldModel, WorldModelConfig
from wmrmoe_ray.envs.config import CMDPConfig
from wmrmoe_ray.offline import wm_check as W


def main() -> None:
    torch.set_num_threads(1)
    name, data = sys.argv[1], sys.argv[2]
    ck = torch.load(f"runs/olexp-{name}.pt", weights_only=True)
    wm = RSSMWorldModel(from_mapping(WorldModelConfig, ck["config"]))
    wm.load_state_dict(ck["state_dict"])
    wm.eval()
    eps = W.episodes_from_table(Path(data))
    pr = W.predict_heldout(wm, eps, 15, 1.0, 8, 1, 0, CMDPConfig(), False, 10)
    lab = pr["real"]["collision_window"]
    f = W.risk_figures(pr["world_model"]["dc"], pr["real"]["dc"], lab)
    print(
        f"{name} {data} pos {int(lab.sum())} AUROC {f['auroc_collision_window']:.3f} "
        f"ratio {f['pre_collision_ratio']:.2f} spearman {f['spearman']:.3f}"
    )


if __name__ == "__main__":
    main()
