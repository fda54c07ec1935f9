"""The training bench's interleaved sampling mode (issue 5's scaling figure)."""

import pytest

from wmrmoe_ray.bench import train as train_bench


def test_interleaved_alternates_one_and_two_runners_on_the_same_pair(ray_local):
    out = train_bench.interleaved("debug", seconds=8.0, rounds=2)
    one, two = out["sampling_1_runner"], out["sampling_2_runners"]
    assert one["runners"] == 1 and two["runners"] == 2
    assert one["env_steps"] > 0 and two["env_steps"] > 0
    assert out["speedup_2_over_1"] == pytest.approx(two["steps_per_s"] / one["steps_per_s"])
    rounds = out["rounds"]
    assert len(rounds) == 2
    # a 1-runner phase hears from one runner only, a 2-runner phase from both; the lone runner
    # alternates between the two
    assert [r["runners_returned_1"] for r in rounds] == [1, 1]
    assert [r["runners_returned_2"] for r in rounds] == [2, 2]
    assert rounds[0]["lone_runner"] != rounds[1]["lone_runner"]
    for r in rounds:
        assert r["ratio"] == pytest.approx(r["steps_per_s_2"] / r["steps_per_s_1"])
    assert 0.0 < one["planner_share"] <= 1.0 and 0.0 < two["runner_busy_fraction"] <= 1.0


def test_interleaved_refuses_zero_rounds():
    with pytest.raises(ValueError, match="rounds"):
        train_bench.interleaved("debug", seconds=1.0, rounds=0)


def test_learner_figure_runs_on_the_asked_threads_and_restores_the_count(ray_local):
    import torch

    before = torch.get_num_threads()
    target = 2 if before != 2 else 3
    figure = train_bench.learner("debug", seconds=1.0, threads=target)
    assert figure["threads"] == target and figure["updates"] > 0
    assert figure["updates_per_s"] == pytest.approx(figure["updates"] / figure["wall_s"])
    assert torch.get_num_threads() == before
