"""The crash audit of a checkpoint: predicted plan cost against the realised H-step cost."""

import numpy as np
import pytest

from wmrmoe_ray.offline.crash_audit import audit, main, render

from .conftest import write_debug_checkpoint


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    env = {"vehicles_count": 6, "duration": 2.0}
    return write_debug_checkpoint(tmp_path_factory.mktemp("ckpt"), 0.7, env)


def test_audit_accounts_for_every_step_and_sums_the_realised_cost(checkpoint):
    r = audit(str(checkpoint), "high", episodes=3, seed_bank=0)
    assert r["episodes"] == 3 and r["lagrange_lambda"] == pytest.approx(0.7)
    total = sum(e["steps"] for e in r["per_episode"])
    assert sum(g["steps"] for g in r["groups"].values()) == total
    pre = r["groups"].get("pre-crash", {"steps": 0})["steps"]
    assert pre <= r["horizon"] * r["crashes"]
    for g in r["groups"].values():
        assert 0.0 <= g["plan_judged_feasible"] <= 1.0 and g["realised_cost"] >= 0.0
        assert sum(g["w_rl_memory_rule"]) == pytest.approx(1.0, abs=1e-5)
    assert "| other |" in render(r)


def test_same_seeds_give_the_same_audit(checkpoint):
    a = audit(str(checkpoint), "medium", episodes=2, seed_bank=0)
    b = audit(str(checkpoint), "medium", episodes=2, seed_bank=0)
    assert a["groups"] == b["groups"]
    assert np.isfinite(a["groups"]["other"]["predicted_cost"])


def test_a_missing_checkpoint_is_named(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["--policy", str(tmp_path)])
    assert "no wmrmoe_policy.pt" in capsys.readouterr().err


def test_plan_truth_leaves_the_episodes_alone_and_prices_the_plan_on_the_true_env(checkpoint):
    a = audit(str(checkpoint), "high", episodes=2, seed_bank=0)
    b = audit(str(checkpoint), "high", episodes=2, seed_bank=0, plan_truth=True)
    for g, s in a["groups"].items():  # the copies' steps do not touch the evaluated env
        assert {k: b["groups"][g][k] for k in s} == s
    assert b["all"]["plan_true_cost"] >= 0.0 and np.isfinite(b["all"]["plan_cost_bias"])
    steps = sum(g["steps"] for g in a["groups"].values())
    pooled = sum(g["steps"] * g["predicted_cost"] for g in a["groups"].values()) / steps
    assert b["all"]["predicted_cost"] == pytest.approx(pooled)
    assert "open loop on a copy" in render(b) and "Exploitation or a blind model?" in render(b)
    assert 0.0 <= b["all"]["some_mean_truly_feasible"] <= 1.0 and b["all"]["means_true_cost"] >= 0.0


def test_plan_truth_equals_the_plan_played_on_a_deep_copy(checkpoint):
    import copy

    from wmrmoe_ray.envs.config import CMDPConfig
    from wmrmoe_ray.envs.highway_cmdp import HighwayCMDPEnv
    from wmrmoe_ray.eval.checkpoint_policy import CheckpointPolicy
    from wmrmoe_ray.offline.crash_audit import _PlanTruth

    policy = CheckpointPolicy(str(checkpoint), CMDPConfig(), {})
    env = HighwayCMDPEnv(CMDPConfig.from_dict({**policy.env_config, "density": "high"}))
    gamma_c = policy.cfg.planner.gamma_c
    truth = _PlanTruth(policy, env, gamma_c)
    obs, info = env.reset(seed=3)
    truth.reset(seed=3, info=info)

    def played(ref_env, seq):
        total = 0.0
        for h, step_action in enumerate(seq):
            _, _, terminated, truncated, step_info = ref_env.step(step_action)
            total += gamma_c**h * step_info["cost"]
            if terminated or truncated:
                break
        return total

    for _ in range(4):
        before = copy.deepcopy(env)
        action = truth.act(obs)
        trace = policy.agent.last_plan["trace"]
        seqs = [trace.plan[0], *trace.gmm_means[0]]
        expected = [played(copy.deepcopy(before), x.float().double().numpy()) for x in seqs]
        assert truth.true_cost == pytest.approx(expected[0], rel=1e-9, abs=1e-12)
        assert truth.alt_true == pytest.approx(expected, rel=1e-9, abs=1e-12)
        assert truth.alt_pred.shape == (len(seqs),) and (truth.alt_pred >= 0.0).all()
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break


def test_a_bad_policy_option_is_a_usage_error(checkpoint, capsys):
    with pytest.raises(SystemExit):
        main(["--policy", str(checkpoint), "--policy-option", "planner.no_such_key=1"])
    assert "no_such_key" in capsys.readouterr().err
