"""offline/proposal_check.py: each expert's proposals in the model, and the RL expert alone."""

import math

from wmrmoe_ray.offline import proposal_check

from .conftest import write_debug_checkpoint

ENV = {"vehicles_count": 8, "duration": 2.0}


def test_proposals_of_every_expert_are_rolled_out_from_the_kept_states(tmp_path):
    (tmp_path / "checkpoint").mkdir()
    write_debug_checkpoint(tmp_path / "checkpoint", 0.5, ENV)
    rows = proposal_check.proposal_table(str(tmp_path), episodes=2, stride=5, candidates=4, env=ENV)
    by = {r["proposals"]: r for r in rows}
    assert list(by) == ["sample", "mode", "ar0.9", "memory (plan)", "rule (plan)"]
    states = by["sample"]["states"]
    assert states == 2 * 4  # 20-step episodes (unless one ends early), every 5th step, two episodes
    for name in ("sample", "mode", "ar0.9"):
        assert by[name]["candidates"] == 4 * states
        assert math.isfinite(by[name]["R"]) and by[name]["C"] >= 0.0 and 0.0 <= by[name]["feasible"] <= 1.0
    assert by["memory (plan)"]["candidates"] + by["rule (plan)"]["candidates"] > 0
    assert by["sample"]["actor_std"] > 0.0


def test_the_rl_expert_alone_drives_whole_episodes(tmp_path):
    (tmp_path / "checkpoint").mkdir()
    write_debug_checkpoint(tmp_path / "checkpoint", 0.0, ENV)
    out = proposal_check.actor_alone(str(tmp_path), episodes=2, env=ENV)
    assert out["crashes"] + out["departures"] <= 2 and len(out["steps"]) == 2
    assert all(1 <= n <= 20 for n in out["steps"]) and len(out["mean_action"]) == 2
    assert proposal_check.actor_alone(str(tmp_path), episodes=2, env=ENV) == out  # repeatable


def test_weaving_is_rolled_out_in_the_model_and_executed_in_the_env_from_the_same_states(tmp_path):
    (tmp_path / "checkpoint").mkdir()
    write_debug_checkpoint(tmp_path / "checkpoint", 0.0, {"vehicles_count": 8, "duration": 4.0})
    rows = proposal_check.weave_check(
        str(tmp_path), episodes=2, lead=5, env={"vehicles_count": 8, "duration": 4.0}
    )
    assert [r["steer_amplitude"] for r in rows] == list(proposal_check.WEAVES)
    for r in rows:
        assert r["states"] + r["ended"] >= 1 and r["C"] >= 0.0 and r["C_env"] >= 0.0
    # the env's comfort term prices full weaving far below holding the wheel
    assert rows[-1]["R_env"] < rows[0]["R_env"] - 5.0
