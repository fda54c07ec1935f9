"""Does the observation alone tell a collision step from the others? (docs/WORLD_MODEL.md)

python docs/records/2026-12-22/crash-steps/scripts/obsclf.py RUN/checkpoint HELDOUT.parquet

An MLP classifier (scikit-learn, 2 x 64) trained on the observations of a checkpoint's replay
(every collision row, 20 000 others) and judged on the held-out collision steps: AUROC. Ran on
runs/t2's checkpoint (85 168 env steps) and its planner's held-out episodes: 0.993.
"""

import pickle
import sys

import numpy as np
import pandas as pd
from sklearn.metrics import roc_auc_score
from sklearn.neural_network import MLPClassifier


def main(ckpt: str, heldout: str) -> None:
    with open(f"{ckpt}/algorithm_state.pkl", "rb") as f:
        rows = pickle.load(f)["wmrmoe"]["replay"]["rows"]
    x, y = rows["obs"], rows["cost"] >= 5
    df = pd.read_parquet(heldout)
    xh, yh = np.stack(df.obs.values), df.crashed.values
    rng = np.random.default_rng(0)
    idx = np.r_[np.flatnonzero(y), rng.choice(np.flatnonzero(~y), 20000, replace=False)]
    clf = MLPClassifier((64, 64), max_iter=300, random_state=0).fit(x[idx], y[idx])
    print(
        "observation -> collision step, held-out AUROC",
        round(roc_auc_score(yh, clf.predict_proba(xh)[:, 1]), 3),
    )
    c = xh[yh]
    print("held-out collision steps, nearest neighbour dx (m):", np.round(c[:, 6] * 100, 1))
    print("                                        dy (m):", np.round(c[:, 7] * 16, 1))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
