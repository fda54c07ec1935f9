"""Learning curves from results.parquet and the comparison table of evaluations."""

import json
import math

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tests.test_summary import records
from wmrmoe_ray.report.curves import (
    ReportError,
    compare_main,
    compare_rows,
    curves_main,
    learning_curve,
)


def results_columns():
    # 6 iterations of 100 env steps; episodes is RLlib's lifetime count
    return {
        "env_steps": np.array([100, 200, 300, 400, 500, 600], float),
        "episodes": np.array([1, 1, 4, 4, 5, 7], float),
        "SR": np.array([0.0, np.nan, 100.0, np.nan, 0.0, 50.0]),
        "AER": np.array([10.0, np.nan, 40.0, np.nan, 5.0, 20.0]),
        "AEC": np.array([1.0, np.nan, 2.0, np.nan, 3.0, 4.0]),
        "planned_frac": np.array([0.0, np.nan, 0.0, np.nan, 1.0, 1.0]),
    }


def test_bins_weight_each_iteration_by_its_finished_episodes():
    rows = learning_curve(results_columns(), bin_steps=300)
    assert [(r["env_steps_from"], r["env_steps_to"]) for r in rows] == [(0, 300), (300, 600)]
    first, second = rows
    assert first["episodes"] == 4  # 1 + 0 + 3
    assert first["SR"] == pytest.approx((0.0 * 1 + 100.0 * 3) / 4)
    assert first["AER"] == pytest.approx((10.0 * 1 + 40.0 * 3) / 4)
    assert second["episodes"] == 3  # 0 + 1 + 2
    assert second["AEC"] == pytest.approx((3.0 * 1 + 4.0 * 2) / 3)
    assert second["planned"] == pytest.approx(1.0) and first["planned"] == pytest.approx(0.0)


def test_a_bin_without_finished_episodes_is_nan_not_zero():
    cols = results_columns()
    rows = learning_curve(cols, bin_steps=100)
    assert rows[1]["episodes"] == 0 and math.isnan(rows[1]["SR"])


def test_bad_input_is_named(tmp_path, capsys):
    with pytest.raises(ReportError, match="bin-steps"):
        learning_curve(results_columns(), 0)
    cols = results_columns()
    del cols["AEC"]
    with pytest.raises(ReportError, match="AEC"):
        learning_curve(cols, 100)
    assert curves_main([str(tmp_path)]) == 2
    assert "not found" in capsys.readouterr().err
    (tmp_path / "results.parquet").write_text("not parquet")
    assert curves_main([str(tmp_path)]) == 2
    assert "not a readable Parquet" in capsys.readouterr().err


def test_curves_command_writes_its_table_and_plot(tmp_path):
    pq.write_table(pa.table(results_columns()), tmp_path / "results.parquet")
    assert curves_main([str(tmp_path), "--bin-steps", "300", "--plot", str(tmp_path / "c.png")]) == 0
    text = (tmp_path / "curves.md").read_text()
    assert "| 0-300 | 4 | 75.0 | 32.5 | 1.75 | 0.00 |" in text
    assert (tmp_path / "c.png").stat().st_size > 1000


def test_routing_over_training_is_binned_like_the_episodes(tmp_path):
    """The router's weights and the elite shares (episode-weighted, as SR) and lambda (the mean of
    the bin's iterations) come out per bin, in the table and on a fourth panel."""
    cols = results_columns()
    cols["w_rl"] = np.array([np.nan, np.nan, np.nan, np.nan, 0.2, 0.5])
    cols["w_memory"] = 1.0 - cols["w_rl"]
    cols["w_rule"] = np.zeros(6)
    cols["elite_rl"] = np.array([np.nan, np.nan, np.nan, np.nan, 0.1, 0.4])
    cols["elite_memory"] = 1.0 - cols["elite_rl"]
    cols["elite_rule"] = np.zeros(6)
    cols["lambda"] = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 8.0])
    first, second = learning_curve(cols, bin_steps=300)
    assert math.isnan(first["w_rl"]) and first["lambda"] == pytest.approx(1.0)
    assert second["w_rl"] == pytest.approx((0.2 * 1 + 0.5 * 2) / 3)
    assert second["elite_rl"] == pytest.approx((0.1 * 1 + 0.4 * 2) / 3)
    assert second["lambda"] == pytest.approx(5.0)
    pq.write_table(pa.table(cols), tmp_path / "results.parquet")
    assert curves_main([str(tmp_path), "--bin-steps", "300", "--plot", str(tmp_path / "c.png")]) == 0
    text = (tmp_path / "curves.md").read_text()
    assert (
        "router weight rl / memory / rule" in text
        and "| 0.40 / 0.60 / 0.00 | 0.30 / 0.70 / 0.00 | 5.0 |" in text
    )


def write_eval(d, policy, seed_bank=0, shift=0.0):
    d.mkdir()
    recs = [
        {
            **r,
            "policy": policy,
            "seed": i % 5,
            "return": r["return"] + shift * (i % 5),
            "return_effi": 1.0,
            "return_comf": -2.0,
        }
        for i, r in enumerate(records())
    ]
    pq.write_table(pa.Table.from_pylist(recs), d / "episodes.parquet")
    (d / "run.json").write_text(
        json.dumps({"seed_bank": seed_bank, "seeds": [0, 4], "episodes_per_density": 5})
    )


def test_compare_puts_evaluations_in_one_table_and_refuses_other_seeds(tmp_path):
    write_eval(tmp_path / "a", "wmrmoe")
    write_eval(tmp_path / "b", "idm-mobil")
    rows, _ = compare_rows([tmp_path / "a", tmp_path / "b"])
    assert [n for n, _ in rows] == ["wmrmoe", "idm-mobil"]
    assert rows[0][1]["high"]["SR"]["mean"] == pytest.approx(80.0)
    assert compare_main([str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "t.md")]) == 0
    assert "| idm-mobil | 100.0 ± 0.0 |" in (tmp_path / "t.md").read_text()
    # paired by seed: b's return is a's plus 0, 1, 2, 3, 4 on seeds 0..4 -> mean 2, se std/sqrt(5)
    write_eval(tmp_path / "s", "shifted", shift=1.0)
    rows, _ = compare_rows([tmp_path / "a", tmp_path / "s"])
    assert "paired_aer_diff" not in rows[0][1]["low"]
    p = rows[1][1]["high"]["paired_aer_diff"]
    assert p["episodes"] == 5 and p["mean"] == pytest.approx(2.0)
    assert p["se"] == pytest.approx(np.std([0, 1, 2, 3, 4], ddof=1) / math.sqrt(5))
    assert rows[1][1]["low"]["return_comf"] == pytest.approx(-2.0)
    assert compare_main([str(tmp_path / "a"), str(tmp_path / "s"), "--out", str(tmp_path / "p.md")]) == 0
    assert "| 1.0 | -2.0 | +2.0 ± 0.7 (5 seeds) |" in (tmp_path / "p.md").read_text()
    write_eval(tmp_path / "c", "idm-mobil", seed_bank=1)
    with pytest.raises(ReportError, match="same seed bank"):
        compare_rows([tmp_path / "a", tmp_path / "c"])


def test_the_learning_check_compares_the_first_and_last_planned_windows(tmp_path):
    from wmrmoe_ray.report.curves import learning_check

    steps = np.arange(1, 101) * 1000.0  # 100 iterations of 1 000 env steps, 2 episodes each
    aer = np.where(steps <= 30_000, 10.0, 50.0)  # prefill
    aer = np.where((steps > 30_000) & (steps <= 50_000), 60.0 + (steps % 2000 > 0) * 4.0, aer)
    aer = np.where(steps > 80_000, 80.0 + (steps % 2000 > 0) * 4.0, aer)
    cols = {"env_steps": steps, "episodes": np.arange(1, 101) * 2.0, "AER": aer}
    c = learning_check(cols, planner_start=30_000, window=20_000)
    assert c["first_AER"] == pytest.approx(62.0) and c["last_AER"] == pytest.approx(82.0)
    assert c["first_episodes"] == c["last_episodes"] == 40 and not c["overlap"]
    # 20 iterations alternating +-2 around the mean: SE = sqrt(20 * 2^2 * 2^2) / 40
    assert c["first_se"] == pytest.approx(math.sqrt(20 * 16) / 40)
    assert c["z"] == pytest.approx(20.0 / math.hypot(c["first_se"], c["last_se"]))
    short = learning_check(cols, planner_start=70_000, window=20_000)  # the last window stays planned
    assert short["overlap"] and short["last_AER"] == pytest.approx(np.average(aer[steps > 80_000]))


def test_a_sweeps_curves_are_per_cell_means_and_stds_over_seeds(tmp_path):
    from wmrmoe_ray.report.curves import curves_main, sweep_curves

    sweep = tmp_path / "sweep"
    (sweep / "tune" / "baselines").mkdir(parents=True)
    (sweep / "sweep.json").write_text(json.dumps({"spec": {"name": "baselines"}}))
    for seed, aer in ((0, 10.0), (1, 30.0)):
        trial = sweep / "tune" / "baselines" / f"trial_{seed}"
        trial.mkdir()
        (trial / "params.json").write_text(json.dumps({"cell": {"algo": "sac", "training.seed": seed}}))
        rows = [
            {"env_steps": 100.0 * (i + 1), "episodes": 2.0 * (i + 1), "SR": 50.0, "AER": aer + i, "AEC": 1.0}
            for i in range(4)
        ]
        (trial / "result.json").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    curves = sweep_curves(sweep, bin_steps=200)
    (first, second) = curves["algo=sac"]
    assert (
        first["seeds"] == 2
        and first["AER"] == pytest.approx(20.5)
        and first["AER_std"] == pytest.approx(10.0)
    )
    assert second["AER"] == pytest.approx(22.5) and second["SR_std"] == 0.0
    assert curves_main([str(sweep), "--bin-steps", "200", "--plot", str(tmp_path / "c.png")]) == 0
    assert (tmp_path / "c.png").stat().st_size > 0 and "### algo=sac" in (sweep / "curves.md").read_text()


def test_a_sweeps_routing_weights_over_training_are_means_and_stds_over_seeds(tmp_path):
    """Issue 28's routing-over-training figure: the router weights each trial reported, per bin,
    mean ± std over the cell's seeds; a baseline cell (no weights reported) has none."""
    from wmrmoe_ray.report.curves import curves_main, sweep_curves

    sweep = tmp_path / "sweep"
    (sweep / "tune" / "abl").mkdir(parents=True)
    (sweep / "sweep.json").write_text(json.dumps({"spec": {"name": "abl"}}))
    for algo, seed, w_rl in (("wmrmoe", 0, 0.2), ("wmrmoe", 1, 0.4), ("sac", 0, None)):
        trial = sweep / "tune" / "abl" / f"trial_{algo}_{seed}"
        trial.mkdir()
        (trial / "params.json").write_text(json.dumps({"cell": {"algo": algo, "training.seed": seed}}))
        rows = []
        for i in range(2):
            row = {
                "env_steps": 100.0 * (i + 1),
                "episodes": 2.0 * (i + 1),
                "SR": 50.0,
                "AER": 1.0,
                "AEC": 1.0,
            }
            if w_rl is not None:
                row.update(w_rl=w_rl, w_memory=0.5, w_rule=0.5 - w_rl)
            rows.append(row)
        (trial / "result.json").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    curves = sweep_curves(sweep, bin_steps=200)
    (b,) = curves["algo=wmrmoe"]
    assert b["w_rl"] == pytest.approx(0.3) and b["w_rl_std"] == pytest.approx(0.1)
    assert b["w_rule"] == pytest.approx(0.2) and "w_rl" not in curves["algo=sac"][0]
    assert curves_main([str(sweep), "--bin-steps", "200", "--plot", str(tmp_path / "c.png")]) == 0
    text = (sweep / "curves.md").read_text()
    assert "w_rl" in text and "0.300 ± 0.100" in text


def test_groups_of_single_runs_give_one_curve_per_algorithm_over_its_seeds(tmp_path, capsys):
    """Baseline seeds trained one at a time (`wmrmoe train --algo A --seed S`): `report curves
    A0+A1 B0` gives each group's per-bin mean ± std over its runs, labelled by the runs' algo."""

    def run(name, algo, aer):
        d = tmp_path / name
        d.mkdir()
        (d / "config.json").write_text(json.dumps({"algo": algo}))
        cols = results_columns()
        cols["AER"] = cols["AER"] + aer
        pq.write_table(pa.table(cols), d / "results.parquet")
        return str(d)

    a0, a1, b0 = run("sd-0", "safedreamer", 0.0), run("sd-1", "safedreamer", 10.0), run("sac-0", "sac", 0.0)
    out, plot = tmp_path / "curves.md", tmp_path / "curves.png"
    argv = [f"{a0}+{a1}", b0, "--bin-steps", "300", "--out", str(out), "--plot", str(plot)]
    assert curves_main(argv) == 0
    text = out.read_text()
    assert "### algo=safedreamer" in text and "### algo=sac" in text
    # the first bin's AER: 32.5 for sd-0 and 42.5 for sd-1, so 37.5 ± 5.0 over the two seeds
    assert "| 0-300 | 2 | 75.0 ± 0.0 | 37.5 ± 5.0 | 1.8 ± 0.0 |" in text
    assert "| 0-300 | 1 | 75.0 ± 0.0 | 32.5 ± 0.0 |" in text
    assert plot.stat().st_size > 1000
    # one group mixing two algos is refused with the fix named
    assert curves_main([f"{a0}+{b0}"]) == 2
    assert "different algos" in capsys.readouterr().err
    # a run without its config.json is named
    (tmp_path / "sac-0" / "config.json").unlink()
    assert curves_main([a0, b0]) == 2
    assert "sac-0/config.json" in capsys.readouterr().err
    # a named group needs no config.json
    assert curves_main([f"SAC seeds={b0}", "--bin-steps", "300", "--out", str(out)]) == 0
    assert "### SAC seeds" in out.read_text()
    # runs of different budgets compared at the shortest one's: iterations past 300 steps left out
    assert curves_main([f"{a0}+{a1}", "--bin-steps", "300", "--max-env-steps", "300", "--out", str(out)]) == 0
    assert "| 0-300 | 2 |" in out.read_text() and "300-600" not in out.read_text()
    assert curves_main([a0, b0, "--max-env-steps", "0"]) == 2
    assert "--max-env-steps" in capsys.readouterr().err


def test_a_fixed_split_of_the_candidates_gets_no_router_panel():
    """SafeDreamer's planner.fixed_weights reports the same weights every bin: there is no router
    to draw; weights that move (the method's router) get their panel."""
    from wmrmoe_ray.report.curves import _routed

    fixed = [{"w_rl": 0.05, "w_memory": 0.95, "w_rule": 0.0} for _ in range(3)]
    moving = [{"w_rl": w, "w_memory": 1 - w, "w_rule": 0.0} for w in (0.33, 0.1, 0.02)]
    assert not _routed(fixed) and _routed(moving) and not _routed([{"SR": 1.0}])
