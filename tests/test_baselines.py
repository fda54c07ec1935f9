"""``wmrmoe train --algo sac``: RLlib's SAC on the highway CMDP, checkpoints that ``wmrmoe eval``
evaluates, the same results columns as the method's runs, and bad input refused before Ray."""

import json
import subprocess
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from wmrmoe_ray.baselines.config import baseline_config
from wmrmoe_ray.core.strict_config import ConfigError

SMALL_ENV = ["--env-set", "vehicles_count=6", "--env-set", "duration=3.0"]


def _cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "wmrmoe_ray", *map(str, args)], capture_output=True, text=True
    )


def _train(out, *extra, stop=160):
    cmd = [sys.executable, "-m", "wmrmoe_ray", "train", "--algo", "sac", "--preset", "debug"]
    cmd += ["--rollout-fragment-length", "20", "--num-envs-per-runner", "2", *SMALL_ENV, "--quiet"]
    cmd += ["--out", str(out), "--stop-env-steps", str(stop), *extra]
    return subprocess.run(cmd, capture_output=True, text=True)


def test_sac_trains_checkpoints_resumes_and_evaluates(tmp_path):
    out = tmp_path / "sac"
    first = _train(out, "--method-set", "sac.learning_starts=40")
    assert first.returncode == 0, first.stderr[-3000:]
    rows = pq.read_table(out / "results.parquet").to_pylist()
    assert [r["iteration"] for r in rows] == list(range(1, len(rows) + 1))
    last = rows[-1]
    assert last["env_steps"] >= 160
    # the preset's 0.25 updates per env step (RLlib's round robin, made exact for remote runners):
    # 10 updates per sample of 40-41 steps (2 envs x 20, an episode's reset step aside), from the
    # first sample on (learning_starts 40)
    assert last["learner_updates"] == pytest.approx(0.25 * last["env_steps"], rel=0.05)
    for column in ("SR", "AER", "AEC", "AS", "actor_loss", "critic_loss"):
        assert np.isfinite(last[column]), column
    assert last["w_rl"] is None  # no planner, no router
    saved = json.loads((out / "config.json").read_text())
    assert saved["algo"] == "sac" and saved["method"]["sac"]["learning_starts"] == 40
    policy = torch.load(out / "checkpoint" / "wmrmoe_policy.pt", weights_only=True)
    assert policy["algo"] == "sac" and policy["method"] == saved["method"]
    assert all(k.startswith(("pi_encoder.", "pi.")) for k in policy["state_dict"])

    # resume continues the counters; another --algo or config is refused before Ray starts
    again = _train(out, "--method-set", "sac.learning_starts=40", "--resume", stop=last["env_steps"] + 80)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "holds no replay" not in again.stderr  # the replay came back with the checkpoint
    rows2 = pq.read_table(out / "results.parquet").to_pylist()
    assert rows2[: len(rows)] == rows and rows2[-1]["iteration"] == len(rows2)
    assert rows2[-1]["learner_updates"] == pytest.approx(0.25 * rows2[-1]["env_steps"], rel=0.05)
    assert rows2[-1]["learner_updates"] > last["learner_updates"]
    wrong = _train(out, "--resume", stop=1000)  # learning_starts differs from the saved run's
    assert wrong.returncode == 2 and "differs from the one saved" in wrong.stderr
    other = _cli("train", "--preset", "debug", "--out", out, "--stop-env-steps", 1000, "--resume", *SMALL_ENV)
    assert other.returncode == 2 and "holds a run of --algo sac" in other.stderr, other.stderr[-2000:]

    # wmrmoe eval takes the run directory: its policy acts deterministically, recorded as sac:<run>
    ev = _cli(
        "eval", "--policy", out, "--density", "low", "--episodes", 1, "--workers", 1, "--out", tmp_path / "ev"
    )
    assert ev.returncode == 0, ev.stderr[-3000:]
    episodes = pq.read_table(tmp_path / "ev" / "episodes.parquet").to_pylist()
    assert len(episodes) == 1 and episodes[0]["policy"] == "sac:sac"


def test_the_eval_policy_is_the_trained_module_mode(tmp_path):
    """The policy file's network, rebuilt for eval, gives the learner module's deterministic action."""
    from wmrmoe_ray.baselines.policy import BaselineBatchPolicy, build_sac_module
    from wmrmoe_ray.envs.config import CMDPConfig
    from wmrmoe_ray.rllib.policy_file import save_policy

    cfg = baseline_config("sac", "debug")
    torch.manual_seed(0)
    trained = build_sac_module(cfg, obs_dim=30, act_dim=2)
    state = {k: v + 0.1 * torch.randn_like(v) for k, v in trained.state_dict().items()}
    trained.load_state_dict(state)
    save_policy(str(tmp_path), state, cfg.to_dict(), CMDPConfig().to_dict(), algo="sac")
    policy = BaselineBatchPolicy(str(tmp_path), CMDPConfig(), {})
    obs = np.random.default_rng(0).normal(size=(5, 30)).astype(np.float32)
    with torch.no_grad():
        inputs = trained.forward_inference({"obs": torch.as_tensor(obs)})["action_dist_inputs"]
    mean = inputs[:, :2]
    np.testing.assert_allclose(policy.act(obs, np.ones(5, bool)), torch.tanh(mean).numpy(), atol=1e-6)
    assert not np.allclose(policy.act(obs, np.ones(5, bool))[0], policy.act(obs, np.ones(5, bool))[1])
    with pytest.raises(ValueError, match="take no --policy-option"):
        BaselineBatchPolicy(str(tmp_path), CMDPConfig(), {"planner": {"candidates": 8}})


def test_baseline_configs_refuse_bad_input():
    with pytest.raises(ConfigError, match="Did you mean 'actor_lr'"):
        baseline_config("sac", "cpu", {"sac": {"actorlr": 1e-4}})
    with pytest.raises(ConfigError, match=r"sac\.gamma"):
        baseline_config("sac", "cpu", {"sac": {"gamma": 1.5}})
    with pytest.raises(ConfigError, match=r"unknown --algo 'sak'.*Did you mean 'sac'"):
        baseline_config("sak", "cpu")
    with pytest.raises(ConfigError, match="unknown preset 'big'"):
        baseline_config("sac", "big")
    assert baseline_config("sac", "cpu").sac.updates_per_step == 0.25


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--safety-layer", "rule"], "has none. Drop --safety-layer"),
        (["--method-set", "sac.tau=0"], "sac.tau=0"),
        (["--method-set", "planner.horizon=5"], "unknown config key 'planner'"),
    ],
)
def test_train_refuses_bad_baseline_input_before_ray(tmp_path, extra, message):
    proc = _train(tmp_path / "x", *extra)
    assert proc.returncode == 2 and message in proc.stderr, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr and not (tmp_path / "x").exists()


# -- sac-lag -----------------------------------------------------------------------------------
def test_the_multiplier_rises_while_cost_exceeds_the_limit_and_falls_otherwise():
    from wmrmoe_ray.baselines.lagrange import PIDLagrange

    lag = PIDLagrange(2.0, ki=0.5)
    values = [lag.update(c) for c in (5.0, 5.0, 3.0, 1.0, 0.0, 0.0, 0.0, 0.0)]
    assert values[:3] == pytest.approx([1.5, 3.0, 3.5])  # dual ascent: + ki (J - d)
    assert values[3] < values[2] and values[-1] == 0.0  # falls below the limit, never below 0
    assert lag.update(float("nan")) == 0.0 and lag.updates == 8  # no episode yet: no step
    # PID: the proportional term answers at once, the derivative term to a rising cost
    pid = PIDLagrange(2.0, ki=0.0, kp=1.0, kd=0.0)
    assert pid.update(4.0) == pytest.approx(2.0) and pid.update(1.0) == 0.0
    rising = PIDLagrange(2.0, ki=0.0, kd=10.0, ema=0.5)
    rising.update(2.0)
    assert rising.update(4.0) == pytest.approx(10.0)  # smoothed cost 2 -> 3
    state = lag.state_dict()
    again = PIDLagrange(2.0, ki=0.5)
    again.load_state_dict(state)
    assert again.update(6.0) == lag.update(6.0) == pytest.approx(2.0)
    # no windup: with kp = kd = 0 it is the method's projected dual ascent step for step, so a
    # multiplier held at its cap falls on the first iteration under the limit
    from wmrmoe_ray.core.lagrange import Lagrange, LagrangeConfig

    capped = PIDLagrange(2.0, ki=1.0, max_value=3.0)
    plain = Lagrange(LagrangeConfig(budget=2.0, lr=1.0, max_value=3.0))
    costs = [12.0] * 5 + [1.0, 0.0, 7.0, 1.5]
    assert [capped.update(c) for c in costs] == [plain.update(c)["lagrange/lambda"] for c in costs]
    assert capped.value == pytest.approx(2.5)  # 3 -> 2 -> 0 -> 3 -> 2.5


def test_costs_reach_the_batch_as_each_transitions_step_cost():
    from ray.rllib.env.single_agent_episode import SingleAgentEpisode

    from wmrmoe_ray.baselines.sac_lag import AddCostsToBatch

    episodes = [
        SingleAgentEpisode(
            observations=[np.zeros(3), np.ones(3)],
            infos=[{"cost": 9.0}, {"cost": c}],  # the first info is o_t's, the second a_t's step
            actions=[np.zeros(2)],
            rewards=[1.0],
            len_lookback_buffer=0,
        )
        for c in (0.25, 2.0)
    ]
    batch = AddCostsToBatch()(rl_module=None, batch={}, episodes=episodes)
    assert [v for items in batch["cost"].values() for v in items] == [0.25, 2.0]


def test_sac_lag_trains_its_cost_critic_and_lambda_follows_the_episode_cost(tmp_path):
    out = tmp_path / "lag"
    common = [
        "--algo",
        "sac-lag",
        "--method-set",
        "sac.learning_starts=40",
        "--method-set",
        "lagrange.ki=0.5",
    ]
    hi = _cli(
        *("train", "--preset", "debug", *SMALL_ENV, "--quiet", "--rollout-fragment-length", 20),
        *("--num-envs-per-runner", 2, "--stop-env-steps", 200, *common),
        *("--method-set", "lagrange.cost_limit=0", "--out", out),
    )
    assert hi.returncode == 0, hi.stderr[-3000:]
    rows = pq.read_table(out / "results.parquet").to_pylist()
    lam = [r["lambda"] for r in rows]
    assert all(r["AEC"] > 0 for r in rows) and lam == sorted(lam) and lam[-1] > lam[0] > 0
    policy = torch.load(out / "checkpoint" / "wmrmoe_policy.pt", weights_only=True)
    assert policy["algo"] == "sac-lag" and not any(k.startswith("cf") for k in policy["state_dict"])
    ev = _cli(
        "eval", "--policy", out, "--density", "low", "--episodes", 1, "--workers", 1, "--out", tmp_path / "ev"
    )
    assert ev.returncode == 0, ev.stderr[-3000:]
    assert pq.read_table(tmp_path / "ev" / "episodes.parquet").to_pylist()[0]["policy"] == "sac-lag:lag"


def test_sac_lag_learner_gets_the_costs_and_the_drivers_lambda(ray_local):
    from wmrmoe_ray.baselines.sac_lag import BaselineSACLagConfig, sac_lag_config
    from wmrmoe_ray.envs import ENV_ID
    from wmrmoe_ray.envs.config import CMDPConfig

    cfg = baseline_config(
        "sac-lag", "debug", {"sac": {"learning_starts": 20}, "lagrange": {"cost_limit": 0.0, "ki": 0.5}}
    )
    env = CMDPConfig.from_dict({"vehicles_count": 6, "duration": 3.0}).to_dict()
    base = (
        BaselineSACLagConfig()
        .environment(ENV_ID, env_config=env)
        .env_runners(num_env_runners=0, rollout_fragment_length=20)
    )
    algo = sac_lag_config(cfg, base).build_algo()
    try:
        lams, seen = [], []
        for _ in range(3):
            result = algo.train()
            learner = result["learners"]["default_policy"]
            seen.append(learner["lagrange_lambda"])  # what the learner used in this iteration
            lams.append(result["wmrmoe/lambda"])  # the driver's step after it
            assert learner["cost_mean"] > 0 and np.isfinite(learner["cost_critic_loss"])
        assert seen[1:] == pytest.approx(lams[:-1])  # each iteration learns with the last step's lambda
        assert lams == sorted(lams) and lams[0] > 0
    finally:
        algo.stop()


@pytest.mark.slow
def test_the_baselines_sweep_trains_and_evaluates_every_algo(tmp_path):
    """``wmrmoe tune tune_configs/baselines.yaml --smoke``: one cell per algo, each evaluated
    (about 4.5 min on 2 loaded cores)."""
    import pathlib

    path = pathlib.Path(__file__).resolve().parents[1] / "tune_configs" / "baselines.yaml"
    out = tmp_path / "sweep"
    proc = _cli("tune", path, "--smoke", "--out", out)
    assert proc.returncode == 0, proc.stderr[-3000:]
    cells = {r["cell"] for r in pq.read_table(out / "episodes.parquet").to_pylist()}
    assert cells == {f"algo={a}" for a in ("wmrmoe", "safedreamer", "dreamerv3", "sac", "sac-lag", "cvpo")}


def test_the_reference_benchmark_runs_and_writes_its_record(tmp_path):
    """``wmrmoe bench reference`` at a tiny size (the learning check itself is the full command,
    docs/BASELINES.md): it trains, evaluates deterministically and says whether the target held."""
    out = tmp_path / "ref.json"
    proc = _cli(
        *("bench", "reference", "--algo", "sac-lag", "--preset", "debug", "--steps", 300),
        *("--eval-episodes", 1, "--target", -1e9, "--out", out),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    record = json.loads(out.read_text())
    assert record["passed"] and len(record["eval_returns"]) == 1 and record["curve"][-1]["env_steps"] >= 300
    assert "PASSED" in proc.stdout
    strict = _cli("bench", "reference", "--set", "sac.gama=0.9", "--steps", 10)
    assert strict.returncode == 2 and "Did you mean 'gamma'" in strict.stderr


def test_report_table_gives_a_sweeps_cells_over_training_seeds(tmp_path, capsys):
    import pyarrow as pa

    from wmrmoe_ray.report.table import main

    sweep = tmp_path / "sweep"
    sweep.mkdir()
    (sweep / "sweep.json").write_text(json.dumps({"spec": {"name": "baselines"}}))
    row = {"n_seeds": 3, "episodes": 300, "std_over": "seeds", "AS_mean": 25.0, "AS_std": 1.0}
    rows = [
        {**row, "cell": "algo=sac", "density": d, "SR_mean": sr, "SR_std": 5.0, "AER_mean": 120.0}
        | {"AER_std": 10.0, "AEC_mean": 3.0, "AEC_std": 1.0}
        for d, sr in (("high", 40.0), ("low", 90.0))
    ]
    pq.write_table(pa.Table.from_pylist(rows), sweep / "results.parquet")
    assert main([str(sweep)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("| Algorithm | low SR (%)") and "high AEC |" in out[0]  # density order
    assert out[2] == (
        "| baselines: algo=sac (3 seeds, 100 eps each, ± over seeds) | 90.0 ± 5.0 | 120.0 ± 10.0 | 3.0 ± 1.0 "
        "| 40.0 ± 5.0 | 120.0 ± 10.0 | 3.0 ± 1.0 |"
    )
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "sweep.json").write_text("{}")
    assert main([str(tmp_path / "empty")]) == 2
    assert "not a readable sweep directory" in capsys.readouterr().err


# -- safedreamer -------------------------------------------------------------------------------
def test_safedreamer_is_the_methods_planner_with_one_gaussian_and_a_share_of_actor_plans(tmp_path):
    import argparse

    from wmrmoe_ray.training import add_parser, prepare_train

    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers())
    args = parser.parse_args(
        ["train", "--algo", "safedreamer", "--stop-env-steps", "10", "--out", str(tmp_path / "p")]
    )
    planner = prepare_train(args)["method"].planner
    assert planner.plain_cem and planner.use_rl_expert and planner.uniform_router
    # the CEM's own Gaussian (the memory expert, one component) draws 95 % of the candidates, the
    # Lagrangian actor 5 % (SafeDreamer's mixture_coef); no rule expert
    assert planner.use_memory_expert and not planner.use_rule_expert
    assert tuple(planner.fixed_weights) == (0.05, 0.95, 0.0)
    assert prepare_train(args)["method"].training.prefill_policy == "random"

    out = tmp_path / "sd"
    proc = _cli(
        *("train", "--algo", "safedreamer", "--preset", "debug", *SMALL_ENV, "--quiet"),
        *("--rollout-fragment-length", 20, "--stop-env-steps", 60, "--out", out),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads((out / "config.json").read_text())["algo"] == "safedreamer"
    assert torch.load(out / "checkpoint" / "wmrmoe_policy.pt", weights_only=True)["algo"] == "safedreamer"
    ev = _cli(
        "eval", "--policy", out, "--density", "low", "--episodes", 1, "--workers", 1, "--out", tmp_path / "ev"
    )
    assert ev.returncode == 0, ev.stderr[-3000:]
    record = pq.read_table(tmp_path / "ev" / "episodes.parquet").to_pylist()[0]
    assert record["policy"] == "safedreamer:sd"
    assert record["policy_w_rl"] == pytest.approx(0.05) and record["policy_w_memory"] == pytest.approx(0.95)


# -- cvpo --------------------------------------------------------------------------------------
def test_cvpo_trains_within_its_bounds_and_its_checkpoint_evaluates(ray_local, tmp_path):
    from wmrmoe_ray.baselines.sac_lag import BaselineCVPOConfig, cvpo_config
    from wmrmoe_ray.envs import ENV_ID
    from wmrmoe_ray.envs.config import CMDPConfig

    cfg = baseline_config("cvpo", "debug", {"sac": {"learning_starts": 20}, "cvpo": {"cost_limit": 0.1}})
    env = CMDPConfig.from_dict({"vehicles_count": 6, "duration": 3.0}).to_dict()
    base = (
        BaselineCVPOConfig()
        .environment(ENV_ID, env_config=env)
        .env_runners(num_env_runners=0, rollout_fragment_length=20)
    )
    algo = cvpo_config(cfg, base).build_algo()
    try:
        for _ in range(3):
            learner = algo.train()["learners"]["default_policy"]
            assert learner["estep_kl"] <= cfg.cvpo.e_kl * 1.02  # the E-step meets its bound
            assert learner["cost_mean"] > 0 and np.isfinite(learner["cost_critic_loss"])
            assert learner["alpha_mu"] >= 0 and learner["alpha_sigma"] >= 0
        assert learner["qc_limit"] == pytest.approx(0.1 / 200 * (1 - 0.99**200) / 0.01)
        out = tmp_path / "cvpo" / "checkpoint"
        algo.save_to_path(str(out))
    finally:
        algo.stop()
    policy = torch.load(out / "wmrmoe_policy.pt", weights_only=True)
    assert policy["algo"] == "cvpo" and all(
        k.startswith(("pi_encoder.", "pi.")) for k in policy["state_dict"]
    )
    ev = _cli(
        "eval", "--policy", out, "--density", "low", "--episodes", 1, "--workers", 1, "--out", tmp_path / "ev"
    )
    assert ev.returncode == 0, ev.stderr[-3000:]
    assert pq.read_table(tmp_path / "ev" / "episodes.parquet").to_pylist()[0]["policy"] == "cvpo:cvpo"


# -- dreamerv3 ---------------------------------------------------------------------------------
def test_dreamerv3_trains_checkpoints_and_its_recurrent_policy_evaluates(tmp_path):
    out = tmp_path / "dv3"
    proc = _cli(
        *("train", "--algo", "dreamerv3", "--preset", "debug", *SMALL_ENV, "--quiet"),
        *("--rollout-fragment-length", 20, "--stop-env-steps", 100, "--out", out),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = pq.read_table(out / "results.parquet").to_pylist()
    # training ratio 32 over B x T = 4 x 16 replayed steps: at most one update per 2 env steps
    # (RLlib's DreamerV3 first fills its replay and then keeps to the ratio)
    updates = [r["learner_updates"] for r in rows]
    assert updates == sorted(updates) and 0 < updates[-1] <= rows[-1]["env_steps"] / 2
    assert all(np.isfinite(r["wm_loss"]) for r in rows)
    policy = torch.load(out / "checkpoint" / "wmrmoe_policy.pt", weights_only=True)
    assert policy["algo"] == "dreamerv3" and any(k.startswith("world_model.") for k in policy["state_dict"])
    ev = _cli(
        "eval", "--policy", out, "--density", "low", "--episodes", 1, "--workers", 1, "--out", tmp_path / "ev"
    )
    assert ev.returncode == 0, ev.stderr[-3000:]
    assert pq.read_table(tmp_path / "ev" / "episodes.parquet").to_pylist()[0]["policy"] == "dreamerv3:dv3"


def test_the_dreamer_policy_is_reproducible_per_episode_seed_and_carries_its_state(tmp_path):
    from wmrmoe_ray.baselines.config import baseline_config
    from wmrmoe_ray.baselines.dreamer import module_spec
    from wmrmoe_ray.baselines.policy import BaselineBatchPolicy
    from wmrmoe_ray.envs.config import CMDPConfig
    from wmrmoe_ray.rllib.policy_file import save_policy

    cfg = baseline_config("dreamerv3", "debug")
    torch.manual_seed(0)
    module = module_spec(cfg, 30, 2).build()
    save_policy(str(tmp_path), module.state_dict(), cfg.to_dict(), CMDPConfig().to_dict(), algo="dreamerv3")
    policy = BaselineBatchPolicy(str(tmp_path), CMDPConfig(), {})
    obs = np.random.default_rng(0).normal(size=(4, 2, 30)).astype(np.float32)

    def run(seed):
        policy.reset(seeds=[seed, seed + 1], infos=[{}, {}])
        return np.stack([policy.act(obs[t], np.ones(2, bool)) for t in range(4)])

    first = run(7)
    assert np.array_equal(first, run(7)) and not np.array_equal(first, run(8))
    assert np.all(np.abs(first) <= 1.0) and first.shape == (4, 2, 2)


@pytest.mark.slow
def test_dreamerv3_world_model_loss_falls_on_our_env(ray_local):
    """RLlib's DreamerV3 at the debug size learns a model of the highway CMDP: its world-model
    loss over the last iterations is below that of the first (about 2 min)."""
    from wmrmoe_ray.baselines.build import baseline_algo_config
    from wmrmoe_ray.envs.config import CMDPConfig

    env = CMDPConfig.from_dict({"vehicles_count": 6, "duration": 3.0}).to_dict()
    config = baseline_algo_config(
        "dreamerv3",
        baseline_config("dreamerv3", "debug"),
        env,
        num_env_runners=0,
        num_envs_per_runner=1,
        rollout_fragment_length=20,
    )
    algo = config.build_algo()
    try:
        losses = [algo.train()["learners"]["default_policy"]["WORLD_MODEL_L_total"] for _ in range(30)]
    finally:
        algo.stop()
    print("world-model loss per iteration:", [round(float(x), 2) for x in losses])
    assert np.mean(losses[-5:]) < np.mean(losses[:5]) - 1.0
