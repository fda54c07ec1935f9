import itertools
import json
import math

import numpy as np
import pytest

from wmrmoe_ray.envs.config import CMDPConfig
from wmrmoe_ray.offline import wm_check
from wmrmoe_ray.offline.collect import CollectConfig, episode_seed, run_episode

from .conftest import make_obs

TINY_WM = [
    "deter=16",
    "stoch_groups=4",
    "stoch_classes=4",
    "hidden=16",
    "head_hidden=16",
    "bins=15",
    "seq_len=8",
    "batch_size=4",
]
# 2 s episodes, dense traffic, many swerving bursts: held-out episode 5 of seed 0 ends in a collision
TINY_COLLECT = [
    "densities=[high]",
    "burst_prob=0.5",
    "burst_steer=1.0",
    "burst_len=[10, 20]",
    "env.duration=2.0",
    "env.vehicles_count=6",
    "env.ego_spacing=0.5",
]


def _args(out, *extra):
    argv = [
        "--out",
        str(out),
        "--steps",
        "40",
        "--eval-steps",
        "80",
        "--train-updates",
        "20",
        "--horizon",
        "5",
    ]
    for s in TINY_WM:
        argv += ["--set", s]
    for s in TINY_COLLECT:
        argv += ["--collect-set", s]
    return [*argv, "--no-progress", *extra]


def test_end_to_end_tiny(tmp_path):
    out = tmp_path / "check"
    assert wm_check.main(_args(out)) == 0
    for name in ("results.json", "results.md", "world_model.pt", "train.parquet", "heldout.parquet"):
        assert (out / name).exists(), name
    res = json.loads((out / "results.json").read_text())
    ev = res["evaluation"]
    assert ev["start_points"] > 0 and 0 < ev["positives_collision"] < ev["start_points"]
    for key in ("world_model", "constant_velocity"):
        m = ev[key]
        assert -1.0 <= m["spearman"] <= 1.0
        assert 0.0 <= m["auroc_collision"] <= 1.0
        assert 0.0 <= m["auroc_collision_or_departure"] <= 1.0
        assert math.isfinite(m["mae_discounted_cost"]) and m["predicted_discounted_cost_mean"] >= 0.0
    ci = ev["bootstrap_95"]
    for key in ("world_model/spearman", "constant_velocity/auroc_collision"):
        lo, hi = ci[key]
        assert -1.0 <= lo <= hi <= 1.0
    assert res["training"]["updates"] == 20 and res["training"]["wall_s"] > 0
    assert res["data"]["train"]["steps"] >= 40 and res["targets_met"]["train_steps"] is False
    assert "| RSSM world model |" in (out / "results.md").read_text()
    # existing results are not overwritten; reusing the collected data works
    assert wm_check.main(_args(out)) == 2
    again = tmp_path / "again"
    assert wm_check.main([*_args(again), "--data", str(out), "--train-updates", "2"]) == 0
    assert json.loads((again / "results.json").read_text())["data"]["train"] == res["data"]["train"]
    # evaluating the saved model alone reproduces the figures
    loaded = tmp_path / "loaded"
    argv = [
        "--out",
        str(loaded),
        "--data",
        str(out),
        "--model",
        str(out / "world_model.pt"),
        "--horizon",
        "5",
    ]
    assert wm_check.main([*argv, "--no-progress"]) == 0
    res2 = json.loads((loaded / "results.json").read_text())
    assert res2["training"]["updates"] == 0
    assert res2["evaluation"]["world_model"] == pytest.approx(ev["world_model"])


@pytest.mark.parametrize(
    "extra",
    [
        ["--steps", "0"],
        ["--gamma-c", "1.5"],
        ["--seed", "5000"],
        ["--set", "detr=4"],
        ["--collect-set", "env.vehicle_count=3"],
        ["--data", "/nonexistent"],
        ["--model", "/nonexistent.pt"],
        ["--bootstrap", "-1"],
    ],
)
def test_rejects_bad_arguments(tmp_path, extra, capsys):
    assert wm_check.main([*_args(tmp_path / "x"), *extra]) == 2
    assert "error" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_metrics_match_references():
    scipy_stats = pytest.importorskip("scipy.stats")
    metrics = pytest.importorskip("sklearn.metrics")
    rng = np.random.default_rng(0)
    x = rng.normal(size=300)
    y = x + rng.normal(size=300)
    y[:40] = 0.0  # ties
    assert wm_check.spearman(x, y) == pytest.approx(scipy_stats.spearmanr(x, y).statistic, abs=1e-12)
    label = y > 0.5
    score = np.round(x, 1)  # ties in the score
    assert wm_check.auroc(score, label) == pytest.approx(metrics.roc_auc_score(label, score), abs=1e-12)
    assert math.isnan(wm_check.auroc(score, np.zeros(300, dtype=bool)))
    assert math.isnan(wm_check.spearman(np.ones(5), np.arange(5.0)))


def test_start_points_and_real_targets():
    steps = 10
    ep = {
        "obs": np.zeros((steps + 1, 30), dtype=np.float32),
        "cost": np.r_[0.0, np.full(steps, 0.1)].astype(np.float32),
        "cont": np.ones(steps + 1, dtype=np.float32),
        "crashed": np.zeros(steps + 1, dtype=bool),
        "offroad": np.zeros(steps + 1, dtype=bool),
    }
    # truncated episode: only windows that fit
    np.testing.assert_array_equal(wm_check.start_points(ep, 4, 1), np.arange(0, 7))
    # terminated by a collision on the last step: every start point counts, windows end there
    ep["cont"][-1] = 0.0
    ep["crashed"][-1] = True
    ep["cost"][-1] = 5.1
    ts = wm_check.start_points(ep, 4, 1)
    np.testing.assert_array_equal(ts, np.arange(0, 10))
    real = wm_check.real_targets(ep, ts, 4, 0.5)
    assert real["dc"][0] == pytest.approx(0.1 * (1 + 0.5 + 0.25 + 0.125))
    assert real["dc"][9] == pytest.approx(5.1)
    assert real["dc"][8] == pytest.approx(0.1 + 0.5 * 5.1)
    np.testing.assert_array_equal(real["collision"], ts >= 6)


def test_constant_velocity_reference():
    cfg = CMDPConfig()
    lay = cfg.layout()
    # a car stopped 15 m ahead in the ego's lane: rear-end collision within 1.5 s at 25 m/s
    blocked = make_obs(lay, ego_y=4.0, ego_v=25.0, neighbours=[(15.0, 0.0, -19.9)])
    free = make_obs(lay, ego_y=4.0, ego_v=25.0, neighbours=[(60.0, 4.0, 0.0)])
    pred = wm_check.constant_velocity_predictions(np.stack([blocked, free]), 15, 0.97, cfg)
    assert pred["collision"].tolist() == [True, False]
    assert pred["dc"][0] > cfg.cost.c_col * 0.97**15 and pred["dc"][1] < 0.1
    # drifting off the road edge at 3 m/s lateral speed from lane 3's centre
    drift = make_obs(lay, ego_y=12.0, ego_v=25.0, heading=0.12)
    p = wm_check.constant_velocity_predictions(drift[None], 15, 0.97, cfg)
    assert p["event"][0] and not p["collision"][0]


def test_collected_rows_follow_the_batch_conventions():
    cfg = CollectConfig(env={"duration": 0.5, "vehicles_count": 5})
    rows = run_episode(cfg, 0, 0, heldout=True)
    assert rows[0]["is_first"] and rows[0]["prev_action"] == [0.0, 0.0] and rows[0]["reward"] == 0.0
    assert rows[-1]["is_last"] and sum(r["is_last"] for r in rows) == 1
    for prev, row in itertools.pairwise(rows):
        assert row["prev_action"] == prev["action"] and row["t"] == prev["t"] + 1
    assert all(r["episode"] == episode_seed(0, 0, True) for r in rows)
    assert episode_seed(0, 0, True) != episode_seed(0, 0, False)
