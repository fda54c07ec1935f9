"""Recorded decisions (``wmrmoe record plans``) and the mechanism figures built from them
(``wmrmoe report plans``): modes, routing within an episode, rollout fidelity."""

import numpy as np
import pytest

from wmrmoe_ray.offline import record_plans
from wmrmoe_ray.report import plans

from .conftest import write_debug_checkpoint

ENV = {"vehicles_count": 6, "duration": 2.0}


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return write_debug_checkpoint(tmp_path_factory.mktemp("ckpt"), 0.7, ENV)


@pytest.fixture(scope="module")
def recording(checkpoint, tmp_path_factory):
    out = tmp_path_factory.mktemp("rec")
    assert record_plans.main(["--policy", str(checkpoint), "--out", str(out), "--episodes", "3"]) == 0
    return out


def test_every_decision_is_recorded_and_the_episodes_are_those_of_an_unrecorded_run(checkpoint, recording):
    from wmrmoe_ray.envs.config import CMDPConfig
    from wmrmoe_ray.envs.highway_cmdp import HighwayCMDPEnv
    from wmrmoe_ray.eval.checkpoint_policy import CheckpointPolicy
    from wmrmoe_ray.eval.episode import run_episode
    from wmrmoe_ray.eval.seeds import eval_seeds

    a, meta = plans.load(recording)
    assert meta["decisions"] == len(a["t"]) == sum(e["steps"] for e in meta["episodes"])
    n, m = meta["planner"]["candidates"], meta["planner"]["components"]
    assert a["candidate_first_actions"].shape[1:] == (n, 2) and a["gmm_means"].shape[1] == m
    np.testing.assert_allclose(a["router_weights"].sum(1), 1.0, atol=1e-5)
    # the CEM shadow draws from its own stream: the acting planner's episodes are unchanged
    policy = CheckpointPolicy(str(checkpoint), CMDPConfig(), {"seed": 0})
    env = HighwayCMDPEnv(CMDPConfig.from_dict({**policy.env_config, "density": "medium"}))
    for ep, seed in zip(meta["episodes"], eval_seeds(3, 1), strict=True):
        rec = run_episode(env, policy, int(seed))
        assert (rec["steps"], rec["return"]) == (ep["steps"], pytest.approx(ep["return"], abs=1e-9))
    # plain CEM executes its final mean; the open-loop prediction stops at the episode's end
    np.testing.assert_allclose(a["cem_action"], np.clip(a["cem_mean"][:, 0], -1, 1), atol=1e-6)
    H = meta["planner"]["horizon"]
    for e in meta["episodes"]:
        rows = np.flatnonzero(a["episode"] == e["episode"])
        T = len(rows)
        for k in range(H):
            past_end = a["t"][rows] + k >= T
            assert np.isnan(a["pred_cost"][rows, k]).tolist() == past_end.tolist()


def test_the_fidelity_table_pairs_each_prediction_with_the_real_observation_k_steps_on(recording):
    a, meta = plans.load(recording)
    perfect = dict(a)
    pred = np.full_like(a["pred_obs"], np.nan, dtype=np.float32)
    for r in range(len(a["t"])):
        rows = np.flatnonzero((a["episode"] == a["episode"][r]) & (a["t"] >= a["t"][r]))
        rows = rows[np.argsort(a["t"][rows])][: pred.shape[1]]
        pred[r, : len(rows)] = a["next_obs"][rows]
    perfect["pred_obs"] = pred
    fid = plans.fidelity(perfect, meta)
    assert [r["k"] for r in fid["rows"]] == list(range(meta["planner"]["horizon"] + 1))  # 0: reconstruction
    for row in fid["rows"][1:]:
        assert row["model_ego_y_m"] == pytest.approx(0.0, abs=1e-2)  # float16 storage only
        assert row["model_ego_vx_mps"] == pytest.approx(0.0, abs=1e-2)
    real = plans.fidelity(a, meta)  # the untrained model is far off; the reference is close
    assert real["rows"][1]["model_ego_vx_mps"] > real["rows"][1]["cv_ego_vx_mps"]
    assert real["rows"][0]["model_ego_vx_mps"] > 0.0 and real["rows"][0]["cv_ego_vx_mps"] == 0.0


def test_modes_are_counted_as_distinct_and_an_action_between_them_is_found():
    w = np.array([0.5, 0.45, 0.05])
    mu = np.array([[-0.5, 0.0], [0.5, 0.0], [0.0, 0.9]])
    sd = np.full((3, 2), 0.1)
    assert plans.distinct_pairs(w, mu, sd) == [(0, 1)]  # the light third is no mode
    assert plans.falls_between(np.array([0.0, 0.0]), mu, sd, [(0, 1)])
    assert not plans.falls_between(np.array([0.48, 0.0]), mu, sd, [(0, 1)])  # on a mode
    assert not plans.falls_between(np.array([0.0, 0.8]), mu, sd, [(0, 1)])  # off the segment's middle
    close = np.array([[-0.05, 0.0], [0.05, 0.0], [0.0, 0.0]])
    assert plans.distinct_pairs(w, close, sd) == []  # one pooled std apart: one mode


def test_the_report_writes_its_figures_and_tables(recording, tmp_path, capsys):
    assert plans.main([str(recording), "--out", str(tmp_path)]) == 0
    for name in ("modes.png", "routing_episode.png", "fidelity.png", "plans.md", "plans.json"):
        assert (tmp_path / name).stat().st_size > 0
    text = capsys.readouterr().out
    assert "between two modes" in text and "| 1 |" in text


def test_bad_input_is_named_before_any_work(checkpoint, recording, tmp_path, capsys):
    with pytest.raises(SystemExit):
        plans.main([str(tmp_path)])
    assert "wmrmoe record plans" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        plans.main([str(recording), "--episode", "99"])
    assert "episode 99 is not in the recording" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        record_plans.main(["--policy", str(tmp_path), "--out", str(tmp_path / "x")])
    assert "no planner checkpoint" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        record_plans.main(["--policy", str(checkpoint), "--out", str(recording)])
    assert "--overwrite" in capsys.readouterr().err


def test_the_report_page_shows_a_recording(recording, tmp_path):
    from wmrmoe_ray.report.html import build

    held = build([recording], tmp_path)
    assert held["plans"] == [str(recording)]
    page = (tmp_path / "index.html").read_text()
    for name in plans.FIGURES:
        assert f'src="plans-0-{name}.png"' in page and (tmp_path / f"plans-0-{name}.png").stat().st_size > 0
    assert "between two modes" in page
