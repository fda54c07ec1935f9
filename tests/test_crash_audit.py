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
