"""The cost a world model predicts at its own training replay's collision rows (docs/WORLD_MODEL.md).

python docs/records/2026-12-22/crash-steps/scripts/replaycheck.py RUN/checkpoint [MODEL ...]

For the first 300 rows of the checkpoint's replay whose cost is >= 5 (collisions), the posterior
is filtered over up to 63 rows before it, and the cost predicted there is printed beside the mean
predicted on the rows before. MODEL: a `wmrmoe train` run or a world_model.pt (default: the
checkpoint's). Ran on runs/t2 (85 168 env steps): 1.58 at collision rows, 0.11 before them.
"""

import pickle
import sys

import numpy as np
import torch

from wmrmoe_ray.offline.wm_check import _load_model


def main(ckpt: str, models: list[str]) -> None:
    torch.set_num_threads(1)
    with open(f"{ckpt}/algorithm_state.pkl", "rb") as f:
        rows = pickle.load(f)["wmrmoe"]["replay"]["rows"]
    cost, cont, first, obs = rows["cost"], rows["cont"], rows["is_first"], rows["obs"]
    crash = np.flatnonzero(cost >= 5)
    print(f"rows {len(obs)}, cost >= 5: {crash.size}, of them cont = 0: {(cont[crash] == 0).sum()}")
    for path in models or [ckpt]:
        _, wm = _load_model(path)
        at, before = [], []
        g = torch.Generator().manual_seed(0)
        with torch.no_grad():
            for c in crash[:300]:
                lo = c
                while lo > 0 and not first[lo] and c - lo < 63:
                    lo -= 1
                isf = torch.as_tensor(first[lo : c + 1]).clone()
                isf[0] = True
                o = torch.as_tensor(obs[lo : c + 1])[None]
                a = torch.as_tensor(rows["prev_action"][lo : c + 1])[None]
                posts, _ = wm.observe(o, a, isf[None], generator=g)
                p = wm.predict(wm.features({k: v[0] for k, v in posts.items()})).cost
                at.append(float(p[-1]))
                if len(p) > 1:
                    before.append(float(p[:-1].mean()))
        print(f"{path}: predicted at collision rows {np.mean(at):.2f}, before them {np.mean(before):.2f}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
