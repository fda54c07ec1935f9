"""The shield audit of a checkpoint: comfort cost split by plan / shield / switch, trigger shares."""

import pytest

from wmrmoe_ray.offline.shield_audit import GROUPS, audit, main, render

from .conftest import write_debug_checkpoint

# no preset has the rule safety layer: switch it on as a user would with --policy-option
SHIELD = {"safety": {"layer": "rule", "brake": 0.3, "dwell": 2}}


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    env = {"vehicles_count": 8, "duration": 3.0}
    return write_debug_checkpoint(tmp_path_factory.mktemp("ckpt"), 0.5, env)


def test_the_split_accounts_for_every_step_and_the_envs_comfort(checkpoint):
    r = audit(str(checkpoint), "high", episodes=2, seed_bank=1, options=SHIELD)
    assert set(r["groups"]) == set(GROUPS)
    assert sum(g["steps"] for g in r["groups"].values()) * r["episodes"] == r["steps"]
    assert r["comfort"] == pytest.approx(r["env_comfort"], abs=1e-6)  # w_a |da| + w_s |ddelta|
    assert r["comfort"] < 0.0
    shield_steps = sum(r["groups"][g]["steps"] for g in ("switch on", "shield")) * r["episodes"]
    assert r["shielded"] == pytest.approx(shield_steps / r["steps"])
    # every shielded step is one that a trigger or the dwell holds
    assert r["dwell_only"] <= r["shielded"] <= r["cost_trigger"] + r["brake_trigger"] + r["dwell_only"] + 1e-9
    assert "| switch on |" in render(r)


def test_without_the_shield_every_step_is_the_plans(checkpoint):
    r = audit(str(checkpoint), "medium", episodes=1, seed_bank=1)
    assert r["shielded"] == 0.0 and r["groups"]["plan"]["steps"] == r["steps"]


def test_bad_input_is_named(checkpoint, tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["--policy", str(tmp_path)])
    assert "no wmrmoe_policy.pt" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--policy", str(checkpoint), "--policy-option", "safety.accel_envelope"])
    assert "KEY=VALUE" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--policy", str(checkpoint), "--policy-option", "planner.no_such_setting=1"])
    assert "no_such_setting" in capsys.readouterr().err
