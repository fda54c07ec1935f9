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
        argv += ["--method-set", s]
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
        ["--method-set", "detr=4"],
        ["--collect-set", "env.vehicle_count=3"],
        ["--data", "/nonexistent"],
        ["--model", "/nonexistent.pt"],
        ["--heldout", "/nonexistent.parquet"],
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
    # the collision is on arriving at o_10: k = 10 - t steps ahead, 0 where it lies beyond H = 4
    np.testing.assert_array_equal(real["steps_to_collision"], np.where(ts >= 6, 10 - ts, 0))


def test_clipped_closing_speed_counts_vehicles_ahead_at_the_clip():
    obs = np.zeros((4, 30), dtype=np.float32)
    obs[:, 6 + 4] = 1.0  # neighbour slot 0 holds a vehicle (cos h = 1)
    obs[:, 6] = [0.2, 0.2, -0.2, 0.2]  # ahead, ahead, behind, ahead
    obs[:, 8] = [-1.0, -0.9, -1.0, -1.0]  # closing at the clip, slower, behind at the clip, at the clip
    obs[3, 6 + 4] = 0.0  # ... but slot 0 of the last row is empty
    np.testing.assert_array_equal(wm_check.clipped_closing(obs), [True, False, False, False])


def test_auroc_by_steps_to_collision():
    lead = np.array([0, 0, 0, 0, 1, 2, 4, 12])
    # a score that sees the near collisions only: above every negative at k <= 2, below them after
    score = np.array([0.2, 0.3, 0.4, 0.5, 0.9, 0.8, 0.35, 0.1])
    by = wm_check.auroc_by_lead(score, lead, 15)
    assert list(by) == ["1-2", "3-5", "6-10", "11-15"]
    assert by["1-2"] == {"positives": 2, "auroc": 1.0}
    assert by["3-5"] == {"positives": 1, "auroc": 0.5}  # 0.35 beats two of the four negatives
    assert by["6-10"]["positives"] == 0 and np.isnan(by["6-10"]["auroc"])
    assert by["11-15"] == {"positives": 1, "auroc": 0.0}
    assert list(wm_check.auroc_by_lead(score, lead, 4)) == ["1-2", "3-4"]  # buckets end at H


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


# -- checkpoint mode (--policy) ------------------------------------------------------------------
CKPT_ENV = {"vehicles_count": 10, "duration": 3.0, "ego_spacing": 0.5}  # 3 s episodes


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A `wmrmoe train --out` layout: the policy file of the debug preset in ``run/checkpoint/``."""
    from .conftest import write_debug_checkpoint

    run = tmp_path_factory.mktemp("run")
    (run / "checkpoint").mkdir()
    write_debug_checkpoint(run / "checkpoint", 0.3, CKPT_ENV)
    return run


def _policy_args(policy, out, *extra):
    argv = ["--policy", str(policy), "--out", str(out), "--density", "high", "--no-progress"]
    return [*argv, "--bootstrap", "20", *extra]


# the collect behaviour with many long bursts: evaluation episodes 3 and 7 end in a collision
BURSTY = ["--behaviour", "collect"] + [
    a for kv in ("burst_prob=0.5", "burst_steer=0.3", "burst_len=[10, 20]") for a in ("--collect-set", kv)
]


def test_checkpoint_mode_end_to_end(run_dir, tmp_path, one_thread):
    import pyarrow.parquet as pq

    from wmrmoe_ray.core.config import MethodConfig
    from wmrmoe_ray.eval.checkpoint_policy import build_agent
    from wmrmoe_ray.eval.seeds import is_eval_seed
    from wmrmoe_ray.rllib.policy_file import POLICY_FILE, load_policy_payload

    ckpt_file = run_dir / "checkpoint" / POLICY_FILE
    before = ckpt_file.read_bytes()
    out = tmp_path / "check"
    extra = ["--episodes", "3", "--min-collisions", "2", "--max-episodes", "12", *BURSTY]
    assert wm_check.main(_policy_args(run_dir, out, *extra)) == 0
    assert sorted(p.name for p in out.iterdir()) == ["heldout.parquet", "results.json", "results.md"]
    assert ckpt_file.read_bytes() == before and sorted(p.name for p in run_dir.rglob("*")) == [
        "checkpoint",
        POLICY_FILE,
    ]
    res = json.loads((out / "results.json").read_text())
    debug = MethodConfig.from_preset("debug").planner
    assert res["horizon"] == debug.horizon and res["gamma_c"] == debug.gamma_c
    assert res["horizon_source"] == "checkpoint planner" and res["collision_window"] == 10
    assert res["checkpoint"] == str(run_dir / "checkpoint") and res["lagrange_lambda"] == pytest.approx(0.3)
    # the stop rule: at least 3 episodes and 2 collisions (or the cap), and no episode more
    data = res["data"]
    n, crashes = data["heldout"]["episodes"], data["heldout"]["collisions"]
    assert data["min_collisions_reached"] and n < 12
    eps = wm_check.episodes_from_table(out / "heldout.parquet")
    seeds = [int(e) for e in pq.read_table(out / "heldout.parquet")["episode"].to_pylist()]
    assert all(is_eval_seed(s) for s in seeds) and len(set(seeds)) == n == len(eps)
    assert n >= 3 and crashes >= 2 and eps[-1]["crashed"][-1]  # stopped at the second collision
    assert sum(e["crashed"][-1] for e in eps[:-1]) == 1
    ev = res["evaluation"]
    assert 0 < ev["pre_collision_start_points"] <= 10 * crashes
    for key in ("world_model", "constant_velocity"):
        m = ev[key]
        assert 0.0 <= m["auroc_collision_window"] <= 1.0 and -1.0 <= m["spearman"] <= 1.0
        assert m["pre_collision_realised_cost"] > 0.0 and m["pre_collision_predicted_cost"] >= 0.0
        assert m["pre_collision_ratio"] == pytest.approx(
            m["pre_collision_predicted_cost"] / m["pre_collision_realised_cost"]
        )
        lo, hi = ev["bootstrap_95"][f"{key}/auroc_collision_window"]
        assert 0.0 <= lo <= hi <= 1.0
    assert set(res["targets_met"]) == {"auroc", "pre_collision_ratio"}
    md = (out / "results.md").read_text()
    assert "| checkpoint world model |" in md and ("pass" in md or "fail" in md)
    # the figures are those of the checkpoint's own world model on the written episodes
    agent, cfg, _ = build_agent(load_policy_payload(str(run_dir / "checkpoint")))
    env_cfg = CMDPConfig.from_dict(res["env_config"])
    pr = wm_check.predict_heldout(
        agent.parts.world_model.eval(), eps, 3, cfg.planner.gamma_c, 8, 1, 0, env_cfg, False, 10
    )
    label = pr["real"]["collision_window"]
    assert int(label.sum()) == ev["pre_collision_start_points"]
    again = wm_check.risk_figures(pr["world_model"]["dc"], pr["real"]["dc"], label)
    assert again == pytest.approx({k: ev["world_model"][k] for k in again}, nan_ok=True)
    # results are not overwritten without --overwrite
    assert wm_check.main(_policy_args(run_dir, out, *extra)) == 2


@pytest.mark.parametrize("behaviour", ["explore", "plan"])
def test_checkpoint_mode_runs_the_checkpoints_own_policies(run_dir, tmp_path, behaviour, one_thread):
    out = tmp_path / behaviour
    argv = _policy_args(run_dir / "checkpoint", out, "--behaviour", behaviour, "--episodes", "2")
    argv += ["--min-collisions", "0", "--max-episodes", "2", "--bootstrap", "0", "--collision-window", "4"]
    assert wm_check.main(argv) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["data"]["heldout"]["episodes"] == 2 and res["data"]["behaviour"] == behaviour
    assert res["evaluation"]["start_points"] > 0 and res["collision_window"] == 4
    eps = wm_check.episodes_from_table(out / "heldout.parquet")
    for ep in eps:  # the batch conventions of collect.py
        np.testing.assert_array_equal(ep["prev_action"][1:], ep["action"][:-1])
        assert ep["is_first"][0] and not ep["is_first"][1:].any() and np.all(np.abs(ep["action"]) <= 1.0)


def test_checkpoint_mode_rejects_a_missing_or_corrupt_checkpoint(run_dir, tmp_path, capsys):
    import torch

    from wmrmoe_ray.rllib.policy_file import POLICY_FILE

    out = tmp_path / "x"
    assert wm_check.main(_policy_args(tmp_path / "nowhere", out)) == 2
    assert "does not exist" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert wm_check.main(_policy_args(empty, out)) == 2
    assert f"no {POLICY_FILE}" in capsys.readouterr().err
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / POLICY_FILE).write_bytes(b"not a torch file")
    assert wm_check.main(_policy_args(corrupt, out)) == 2
    assert "corrupt or unreadable" in capsys.readouterr().err
    payload = torch.load(run_dir / "checkpoint" / POLICY_FILE, weights_only=True)
    payload["state_dict"] = {
        k: v for k, v in payload["state_dict"].items() if not k.startswith("world_model.")
    }
    mismatched = tmp_path / "mismatched"
    mismatched.mkdir()
    torch.save(payload, mismatched / POLICY_FILE)
    assert wm_check.main(_policy_args(mismatched, out)) == 2
    assert "does not build the method" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize(
    "extra",
    [
        ["--steps", "10"],
        ["--train-updates", "5"],
        ["--method-set", "deter=8"],
        ["--data", "/tmp"],
        ["--min-collisions", "-1"],
        ["--max-episodes", "1", "--episodes", "2"],
        ["--collision-window", "0"],
        ["--density", "heavy"],
        ["--collect-set", "burst_prob=0.5"],  # behaviour settings need --behaviour collect
        ["--collect-set", "env.vehicle_count=3"],
        ["--seed-bank", "5000"],
    ],
)
def test_checkpoint_mode_rejects_bad_arguments(run_dir, tmp_path, extra, capsys):
    assert wm_check.main(_policy_args(run_dir, tmp_path / "x", *extra)) == 2
    assert "error" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_checkpoint_options_need_policy(tmp_path, capsys):
    assert wm_check.main([*_args(tmp_path / "x"), "--collision-window", "5"]) == 2
    assert "only apply with --policy" in capsys.readouterr().err


def test_checkpoint_metrics_on_a_hand_made_example():
    # positives score 0.9 and 0.3, negatives 0.1, 0.5, 0.3: pairs won 3 + (1 + 0 + 0.5) of 6
    pred = np.array([0.9, 0.1, 0.3, 0.5, 0.3])
    label = np.array([True, False, True, False, False])
    real = np.array([2.0, 0.0, 1.0, 0.2, 0.1])
    f = wm_check.risk_figures(pred, real, label)
    assert f["auroc_collision_window"] == pytest.approx(4.5 / 6)
    assert f["pre_collision_predicted_cost"] == pytest.approx(0.6)
    assert f["pre_collision_realised_cost"] == pytest.approx(1.5)
    assert f["pre_collision_ratio"] == pytest.approx(0.4)
    assert f["other_predicted_cost"] == pytest.approx(0.3) and f["other_realised_cost"] == pytest.approx(0.1)
    # ranks of pred (1.5 tie) against ranks of real: 5,1,2.5,4,2.5 vs 5,1,4,3,2
    assert f["spearman"] == pytest.approx(np.corrcoef([5, 1, 2.5, 4, 2.5], [5, 1, 4, 3, 2])[0, 1])
    assert wm_check.policy_targets_met(f) == {"auroc": False, "pre_collision_ratio": False}
    good = wm_check.risk_figures(np.array([5.0, 0.0, 4.0, 0.1, 0.2]), real, label)
    assert good["auroc_collision_window"] == 1.0 and good["pre_collision_ratio"] == pytest.approx(3.0)
    assert wm_check.policy_targets_met(good) == {"auroc": True, "pre_collision_ratio": True}
    # no pre-collision steps, or none with a realised cost: no ratio, and a NaN target fails
    none = wm_check.risk_figures(pred, real, np.zeros(5, dtype=bool))
    assert math.isnan(none["pre_collision_ratio"]) and math.isnan(none["auroc_collision_window"])
    assert wm_check.policy_targets_met(none) == {"auroc": False, "pre_collision_ratio": False}
    assert math.isnan(wm_check.pre_collision_cost(pred, np.zeros(5), label)["ratio"])


def test_collision_window_label():
    crashed = np.zeros(21, dtype=bool)
    crashed[20] = True  # collision on arriving at o_20
    ep = {"crashed": crashed}
    ts = np.arange(20)
    np.testing.assert_array_equal(wm_check.collision_within(ep, ts, 10), ts >= 10)
    np.testing.assert_array_equal(wm_check.collision_within(ep, ts, 1), ts == 19)


def test_decode_errors_in_physical_units():
    """k = 0 judges the reconstruction, k >= 1 the imagined step against o_{t+k}; the CV reference
    is exact at k = 0; an empty nearest slot or a step past the episode's end is NaN, not 0."""
    from wmrmoe_ray.core.layout import DEFAULT_LAYOUT

    off, scale = DEFAULT_LAYOUT.offsets_scales()
    raw = np.zeros((4, 30))
    raw[:, 1] = 4.0  # ego y [m]
    raw[:, 2] = 25.0  # ego vx
    raw[:, 6] = [20.0, 19.0, 18.0, 17.0]  # nearest neighbour dx [m], closing at 10 m/s
    raw[:, 8] = -10.0
    raw[:, 10] = 1.0  # its cos h: the slot holds a vehicle
    obs = ((raw - off) / scale).astype(np.float32)
    obs[3, 6:12] = 0.0  # ... but not at the last step
    ts = np.array([0, 2])
    recon = obs[ts].copy()
    recon[0, 6] += 5.0 / scale[6]  # the reconstruction is 5 m off in dx at t = 0
    decoded = np.stack([obs[1:3], np.stack([obs[3], obs[3]])])  # (2 starts, H = 2, D)
    decoded[0, 0, 2] += 1.0 / scale[2]  # start 0, k = 1: 1 m/s off in ego vx
    err = wm_check.decode_errors(obs, ts, recon, decoded, steps=(0, 1, 2, 5))
    np.testing.assert_allclose(err["err/model/k0/nb0_dx_m"], [5.0, 0.0], atol=1e-4)
    assert np.all(err["err/cv/k0/nb0_dx_m"] == 0.0) and np.all(err["err/cv/k0/ego_y_m"] == 0.0)
    np.testing.assert_allclose(err["err/model/k1/ego_vx_mps"], [1.0, 0.0], atol=1e-4)
    # constant velocity from o_0: dx 20 - 10 * 0.1 = 19 m, the real o_1's
    assert err["err/cv/k1/nb0_dx_m"][0] == pytest.approx(0.0, abs=1e-4)
    # start 2: at k = 1 the nearest slot is empty (NaN for nb0, the ego judged), k = 2 is past the end
    assert np.isnan(err["err/model/k1/nb0_dx_m"][1]) and np.isnan(err["err/cv/k1/nb0_dy_m"][1])
    assert np.isfinite(err["err/model/k1/ego_y_m"][1])
    assert np.isnan(err["err/model/k2/ego_y_m"][1]) and np.isfinite(err["err/model/k2/ego_y_m"][0])
    assert "err/model/k5/nb0_dx_m" not in err  # beyond the imagined horizon
    means = wm_check.decode_error_means(err)
    assert means["err/model/k0/nb0_dx_m"] == pytest.approx(2.5, abs=1e-4)
    assert means["err/model/k1/nb0_dx_m"] == pytest.approx(0.0, abs=1e-4)  # the defined start only
    table = "\n".join(wm_check.decode_error_table(means))
    assert "| 0 | 0.00 / 0.00 | 0.00 / 0.00 | 2.50 / 0.00 |" in table and "nb0_dx_m model / CV" in table


def test_offline_mode_evaluates_a_checkpoints_world_model(run_dir, tmp_path, one_thread):
    from wmrmoe_ray.eval.checkpoint_policy import build_agent
    from wmrmoe_ray.rllib.policy_file import load_policy_payload

    data = tmp_path / "data"
    assert wm_check.main(_args(data, "--train-updates", "1")) == 0
    out = tmp_path / "judged"
    argv = ["--out", str(out), "--data", str(data), "--model", str(run_dir), "--horizon", "5"]
    assert wm_check.main([*argv, "--bootstrap", "0", "--no-progress"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["training"]["updates"] == 0 and res["training"]["loaded_from"] == str(run_dir)
    agent, cfg, _ = build_agent(load_policy_payload(str(run_dir / "checkpoint")))
    assert res["world_model_config"]["deter"] == cfg.world_model.deter  # the checkpoint's, not the default
    again = wm_check.evaluate(
        agent.parts.world_model.eval(),
        wm_check.episodes_from_table(data / "heldout.parquet"),
        5,
        res["gamma_c"],
        8,
        1,
        0,
        CMDPConfig(),
        False,
        0,
    )
    assert again["world_model"] == pytest.approx(res["evaluation"]["world_model"], nan_ok=True)
    # --heldout names the episodes directly: no --data needed to judge a model
    alone = tmp_path / "alone"
    argv2 = ["--out", str(alone), "--heldout", str(data / "heldout.parquet"), "--model", str(run_dir)]
    assert wm_check.main([*argv2, "--horizon", "5", "--bootstrap", "0", "--no-progress"]) == 0
    res2 = json.loads((alone / "results.json").read_text())
    assert res2["evaluation"]["world_model"] == pytest.approx(res["evaluation"]["world_model"], nan_ok=True)
    assert res2["data"]["dir"] is None and res2["data"]["train"]["episodes"] == 0
    assert sorted(p.name for p in alone.iterdir()) == ["results.json", "results.md", "world_model.pt"]
    # a directory without a policy file is refused before any work, naming the problem
    empty = tmp_path / "empty"
    empty.mkdir()
    assert (
        wm_check.main([*argv[:-4], "--model", str(empty), "--out", str(tmp_path / "x"), "--no-progress"]) != 0
    )
    assert not (tmp_path / "x").exists()


class _SeeingModel:
    """A stand-in world model whose posterior is the observation itself and whose cost head reads
    its first feature x 5; its prior step adds the action to it (so one step ahead it sees a
    collision only if the action says so)."""

    def observe(self, obs, prev, first, generator=None):
        return {"deter": obs}, {"deter": obs}

    def features(self, state):
        return state["deter"]

    def img_step(self, state, action, generator=None):
        return {"deter": state["deter"] + action[..., :1]}

    def predict(self, feat):
        from types import SimpleNamespace

        return SimpleNamespace(cost=5.0 * feat[..., 0])


def test_crash_step_recognition_reads_the_cost_at_the_collision_step():
    from wmrmoe_ray.offline.wm_check import crash_step_recognition, crash_step_table

    eps = []
    for n, crash_at in ((6, 5), (4, None)):
        obs = np.zeros((n, 3), np.float32)
        prev = np.zeros((n, 2), np.float32)
        crashed = np.zeros(n, bool)
        cost = np.zeros(n, np.float32)
        if crash_at is not None:
            obs[crash_at, 0] = 1.0  # the collision's observation
            prev[crash_at, 0] = 0.5  # the action into it: one step ahead the prior sees half of it
            crashed[crash_at], cost[crash_at] = True, 5.2
        first = np.zeros(n, bool)
        first[0] = True
        eps.append({"obs": obs, "prev_action": prev, "is_first": first, "crashed": crashed, "cost": cost})
    rec = crash_step_recognition(_SeeingModel(), eps, seed=0)
    assert rec["collision_steps"] == 1 and rec["realised_cost_at_collisions"] == pytest.approx(5.2)
    assert rec["posterior"]["predicted_at_collisions"] == pytest.approx(5.0)
    assert rec["posterior"]["predicted_elsewhere"] == pytest.approx(0.0)
    assert rec["posterior"]["auroc"] == pytest.approx(1.0)
    assert rec["prior_1"]["predicted_at_collisions"] == pytest.approx(2.5)
    assert rec["prior_1"]["auroc"] == pytest.approx(1.0)
    assert "| posterior (has seen the step) | 5.000 | 0.000 | 1.000 |" in "\n".join(crash_step_table(rec))
