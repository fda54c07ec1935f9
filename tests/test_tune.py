"""Sweep files: every file in tune_configs/ loads, validates and builds; bad input fails early."""

import pathlib

import pytest

from wmrmoe_ray.baselines.config import RLLIB_BASELINES
from wmrmoe_ray.core.strict_config import ConfigError
from wmrmoe_ray.tune.spec import ABLATIONS, cell_configs, load_spec

TUNE_DIR = pathlib.Path(__file__).resolve().parents[1] / "tune_configs"
CONFIGS = sorted(TUNE_DIR.glob("*.yaml"))


def test_there_are_the_five_sweeps():
    names = {"seeds", "horizon", "density_eval", "dh_tuning", "dh_tuning_train", "ablations"}
    assert {p.stem for p in CONFIGS} >= names


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
@pytest.mark.parametrize("smoke", [False, True])
def test_every_sweep_file_loads_validates_and_builds(path, smoke, tmp_path):
    from wmrmoe_ray.tune.sweep import param_space, trial_resources

    spec = load_spec(path, smoke=smoke)
    assert spec.description and spec.success  # each file states its budget and success criteria
    assert spec.budget.stop_env_steps >= 1 and spec.budget.densities
    if spec.kind == "train":
        space = param_space(spec)
        assert set(space) == {"spec", "cell"}
        pgf = trial_resources(spec)
        assert len(pgf.bundles) == 1 + spec.runners.num_env_runners
        for cell in spec.cells():
            method, _env = cell_configs(spec, cell)
            for key, value in cell.items():
                if key.startswith("planner.") or key.startswith("training."):
                    section, name = key.split(".")
                    assert getattr(getattr(method, section), name) == pytest.approx(value)
            if "ablation" in cell and cell["ablation"] == "no_rule_expert":
                assert not method.planner.use_rule_expert
            algo = cell.get("algo", "wmrmoe")
            if algo in RLLIB_BASELINES:  # a baseline's own config, at the sweep's preset
                assert type(method).__name__.endswith("BaselineConfig")
            elif algo == "safedreamer":  # the method's config with its overlay
                assert method.planner.plain_cem and not method.planner.use_rule_expert
    else:
        assert spec.checkpoints
    if smoke:
        assert spec.budget.eval_episodes <= 2
        assert spec.kind == "eval" or spec.budget.stop_env_steps <= 100


def test_ablations_cover_the_paper_table():
    spec = load_spec(pathlib.Path(CONFIGS[0]).parent / "ablations.yaml")
    assert set(spec.grid["ablation"]) == set(ABLATIONS)


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"bugdet": {}}, r"unknown config key 'bugdet'.*'budget'"),
        ({"grid": {"planner.horizn": [5]}}, r"planner\.horizn|horizn"),
        ({"grid": {"ablation": ["no_brakes"]}}, "unknown"),
        ({"budget": {"stop_env_steps": 0}}, "stop_env_steps"),
        ({"budget": {"densities": ["extreme"]}}, "extreme"),
        ({"grid": {"planner.horizon": [0]}}, "planner.horizon"),
        ({"runners": {"num_env_runners": -1}}, "num_env_runners"),
        ({"grid": {"algo": ["sak"]}}, "grid.algo: unknown"),
        ({"grid": {"algo": ["sac"], "planner.horizon": [5]}}, "a baseline's cell takes only"),
    ],
)
def test_bad_sweep_input_names_the_problem(overrides, message):
    path = pathlib.Path(CONFIGS[0]).parent / "seeds.yaml"
    with pytest.raises(ConfigError, match=message):
        load_spec(path, overrides=overrides)


def test_spec_set_overrides_a_dotted_grid_key_and_keeps_the_others():
    from wmrmoe_ray.cli.common import parse_assignments

    over = parse_assignments(
        ["grid.planner.horizon=[10,15]", "budget.stop_env_steps=300000"], "--spec-set", flat_under=("grid",)
    )
    assert over == {"grid": {"planner.horizon": [10, 15]}, "budget": {"stop_env_steps": 300000}}
    spec = load_spec(pathlib.Path(CONFIGS[0]).parent / "horizon.yaml", overrides=over)
    assert spec.grid == {"planner.horizon": [10, 15], "training.seed": [0, 1]}
    assert spec.budget.stop_env_steps == 300000


def test_cli_refuses_bad_files_before_ray_starts(tmp_path, capsys):
    import ray

    from wmrmoe_ray.cli.main import main

    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\ndescription: d\nsuccess: s\ngrid: {planner.horizon: [-3]}\n")
    assert main(["tune", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "planner.horizon" in capsys.readouterr().err
    assert main(["tune", str(tmp_path / "missing.yaml"), "--out", str(tmp_path / "o")]) == 2
    assert main(["tune", str(CONFIGS[0]), "--resume", "--out", str(tmp_path / "nothing")]) == 2
    assert not ray.is_initialized()


def test_cell_table_mean_and_std_over_seeds():
    from wmrmoe_ray.report.sweep_table import aggregate_cells

    recs = []
    for seed, ret in ((0, 10.0), (1, 20.0)):
        for _ in range(3):
            recs.append(
                {
                    "cell": "H=5",
                    "density_level": "medium",
                    "train_seed": seed,
                    "return": ret,
                    "cost": 1.0,
                    "success": True,
                    "mean_speed": 25.0,
                    "distance": 500.0,
                }
            )
    (row,) = aggregate_cells(recs)
    assert row["n_seeds"] == 2 and row["episodes"] == 6 and row["std_over"] == "seeds"
    assert row["AER_mean"] == pytest.approx(15.0) and row["AER_std"] == pytest.approx(5.0)
    assert row["SR_mean"] == pytest.approx(100.0)


def test_resume_with_a_changed_spec_is_refused_naming_the_difference(tmp_path, capsys):
    import json

    import ray

    from wmrmoe_ray.cli.main import main
    from wmrmoe_ray.tune.spec import spec_dict

    path = pathlib.Path(CONFIGS[0]).parent / "seeds.yaml"
    spec = load_spec(path, smoke=True)
    out = tmp_path / "sweep"
    (out / "tune" / spec.name).mkdir(parents=True)
    (out / "spec.json").write_text(json.dumps(spec_dict(spec), default=str))
    args = ["tune", str(path), "--smoke", "--out", str(out), "--resume"]
    assert main([*args, "--spec-set", "budget.eval_episodes=1", "--address", "127.0.0.1:1"]) == 2
    err = capsys.readouterr().err
    assert "spec differs" in err and "budget.eval_episodes: 2 -> 1" in err
    assert not ray.is_initialized()
    # the same spec passes this check (and then stops at the unreachable address, before any work)
    assert main([*args, "--address", "127.0.0.1:1"]) == 2
    err = capsys.readouterr().err
    assert "spec differs" not in err and "127.0.0.1:1" in err
    # a sweep saved before a setting existed resumes: the missing key is taken at its default
    older = spec_dict(spec)
    del older["budget"]["checkpoint_every_s"]
    (out / "spec.json").write_text(json.dumps(older, default=str))
    assert main([*args, "--address", "127.0.0.1:1"]) == 2
    err = capsys.readouterr().err
    assert "spec differs" not in err and "127.0.0.1:1" in err
    # ... but not where the new setting differs from that default
    assert main([*args, "--spec-set", "budget.checkpoint_every_s=60", "--address", "127.0.0.1:1"]) == 2
    assert "budget.checkpoint_every_s: 300.0 -> 60" in capsys.readouterr().err


def test_trial_checkpoints_by_iterations_and_by_time():
    from wmrmoe_ray.tune.spec import Budget

    b = Budget(checkpoint_every=10, checkpoint_every_s=300.0)
    assert b.checkpoint_due(20, 5.0) and not b.checkpoint_due(21, 299.0)
    assert b.checkpoint_due(21, 300.0)  # a slow trial saves every 5 minutes whatever its iteration
    assert not Budget(checkpoint_every=10, checkpoint_every_s=0.0).checkpoint_due(21, 1e9)  # 0: off


def test_the_dh_search_draws_its_samples_from_its_seed(monkeypatch):
    from ray.tune.search import basic_variant
    from ray.tune.search.variant_generator import generate_variants

    from wmrmoe_ray.tune.sweep import param_space, search_algorithm

    seen = {}
    monkeypatch.setattr(basic_variant, "BasicVariantGenerator", lambda **kw: seen.update(kw) or "gen")
    spec = load_spec(pathlib.Path(CONFIGS[0]).parent / "dh_tuning_train.yaml")
    assert spec.search is not None and search_algorithm(spec) == "gen"
    assert seen == {"random_state": spec.search.seed}
    assert search_algorithm(load_spec(pathlib.Path(CONFIGS[0]).parent / "seeds.yaml")) is None

    def draws(seed):
        space = param_space(spec)
        return [v["cell"][spec.search.param] for _, v in generate_variants(space, random_state=seed)]

    assert draws(spec.search.seed) == draws(spec.search.seed)
    assert draws(spec.search.seed) != draws(spec.search.seed + 1)


def test_a_failed_trial_is_reported_and_the_others_kept():
    from types import SimpleNamespace

    from wmrmoe_ray.tune.sweep import collect_trials

    ok = SimpleNamespace(
        error=None,
        path="/x/train_trial_a",
        config={"cell": {"training.seed": 0}},
        checkpoint=SimpleNamespace(path="/x/train_trial_a/checkpoint_000001"),
        metrics={"env_steps": 100, "SR": 50.0},
    )
    bad = SimpleNamespace(
        error=RuntimeError("boom\nstack"), path="/x/train_trial_b", config={"cell": {"training.seed": 1}}
    )
    trials = collect_trials([ok, bad])
    assert [t["trial_id"] for t in trials] == ["train_trial_a", "train_trial_b"]
    assert not trials[0].get("failed") and trials[0]["checkpoint"].endswith("checkpoint_000001")
    assert trials[1]["failed"] and trials[1]["error"].startswith("RuntimeError: boom")


def test_a_multi_node_sweep_needs_storage_every_node_reaches():
    from types import SimpleNamespace

    from wmrmoe_ray.cli.common import UsageError
    from wmrmoe_ray.tune.command import _check_storage
    from wmrmoe_ray.tune.sweep import is_uri

    two = SimpleNamespace(nodes=lambda: [{"Alive": True}, {"Alive": True}, {"Alive": False}])
    one = SimpleNamespace(nodes=lambda: [{"Alive": True}])
    with pytest.raises(UsageError, match=r"2 nodes.*--storage"):
        _check_storage(None, two)
    _check_storage("s3://bucket/sweeps", two)
    _check_storage("/mnt/nfs/sweeps", two)
    _check_storage(None, one)
    assert is_uri("s3://b/p") and is_uri("gs://b") and not is_uri("/mnt/nfs/x")


def test_a_sweep_whose_trial_the_cluster_cannot_place_is_refused_before_any_trial(tmp_path, monkeypatch):
    """baselines.yaml's trial takes 3 logical CPUs (learner + 2 env runners): a local runtime is
    sized for it, as `wmrmoe train` is, and a cluster too small for it is refused with the fix,
    where Tune would leave the trial pending forever."""
    from types import SimpleNamespace

    import wmrmoe_ray.cluster
    from wmrmoe_ray.cli.common import UsageError
    from wmrmoe_ray.cli.main import build_parser
    from wmrmoe_ray.tune.command import _check_capacity
    from wmrmoe_ray.tune.sweep import trial_cpus

    spec = load_spec(TUNE_DIR / "baselines.yaml")
    assert trial_cpus(spec) == 3
    with pytest.raises(UsageError, match=r"CPU: 3 per trial, the cluster has 2.*num_env_runners=1"):
        _check_capacity(spec, SimpleNamespace(cluster_resources=lambda: {"CPU": 2.0}))
    _check_capacity(spec, SimpleNamespace(cluster_resources=lambda: {"CPU": 3.0}))
    tagged = load_spec(TUNE_DIR / "baselines.yaml", overrides={"runners": {"rollout_resource": "rollout"}})
    with pytest.raises(UsageError, match=r"rollout: 2 per trial, the cluster has 1"):
        _check_capacity(tagged, SimpleNamespace(cluster_resources=lambda: {"CPU": 8.0, "rollout": 1.0}))

    asked = {}

    class Stop(Exception):
        pass

    def fake_init(address, *, num_cpus=None, quiet=True):
        asked["num_cpus"] = num_cpus
        raise Stop

    monkeypatch.setattr(wmrmoe_ray.cluster, "init_ray", fake_init)
    monkeypatch.setattr("os.cpu_count", lambda: 2)
    args = build_parser().parse_args(["tune", str(TUNE_DIR / "baselines.yaml"), "--out", str(tmp_path / "s")])
    with pytest.raises(Stop):
        args.func(args)
    assert asked["num_cpus"] == 3


def test_an_unfinished_trial_is_not_evaluated_or_cached(tmp_path, capsys):
    """A stopped sweep's running trial has only an early checkpoint: evaluating it would report
    (and cache, for the resumed sweep) a result of a partly trained policy."""
    from wmrmoe_ray.tune.sweep import evaluate_trials

    spec = load_spec(pathlib.Path(CONFIGS[0]).parent / "seeds.yaml", smoke=True)
    trial = {
        "trial_id": "t0",
        "cell": {},
        "checkpoint": str(tmp_path / "no-such-checkpoint"),  # evaluating it would raise
        "metrics": {"env_steps": spec.budget.stop_env_steps - 1},
    }
    assert evaluate_trials(spec, tmp_path, [trial], workers=1, progress=False) == []
    assert not any((tmp_path / "eval").iterdir())
    assert "stopped at" in capsys.readouterr().err


def _eval_sweep_file(tmp_path, checkpoints, extra=""):
    f = tmp_path / "front.yaml"
    f.write_text(
        "name: front\ndescription: d\nsuccess: s\nkind: eval\n"
        f"checkpoints: [{', '.join(str(c) for c in checkpoints)}]\n"
        "env: {vehicles_count: 6, duration: 1.0}\n"
        "search: {param: planner.cost_budget, low: 0.1, high: 3.0, log: true, num_samples: 3, seed: 4}\n"
        "objective: {metric: AER, density: medium, constraint: {metric: SR, op: '>=', value: 0.0}}\n"
        "budget: {eval_episodes: 2, densities: [medium], seed_bank: 1}\n" + extra
    )
    return f


def test_an_eval_search_draws_its_budgets_from_its_seed_and_runs_each_checkpoint_as_a_seed(
    tmp_path, monkeypatch
):
    from wmrmoe_ray.eval import harness
    from wmrmoe_ray.eval.seeds import eval_seeds
    from wmrmoe_ray.report.sweep_table import aggregate_cells
    from wmrmoe_ray.tune.sweep import run_eval_sweep

    from .conftest import write_debug_checkpoint

    env = {"vehicles_count": 6, "duration": 1.0}
    ckpts = []
    for i in range(2):
        (tmp_path / f"c{i}").mkdir()
        ckpts.append(write_debug_checkpoint(tmp_path / f"c{i}", 1.0, env))
    spec = load_spec(_eval_sweep_file(tmp_path, ckpts))
    values = [c["planner.cost_budget"] for c in spec.eval_cells()]
    assert len(set(values)) == 3 and all(0.1 <= v <= 3.0 for v in values)
    again = load_spec(_eval_sweep_file(tmp_path, ckpts))
    assert values == [c["planner.cost_budget"] for c in again.eval_cells()]
    other = load_spec(_eval_sweep_file(tmp_path, ckpts), overrides={"search": {"seed": 5}})
    assert values != [c["planner.cost_budget"] for c in other.eval_cells()]

    calls = []

    def fake_run_tasks(policy, tasks, workers, progress=True, batch=1, *, done=None, on_job=None):
        calls.append((policy.path, dict(policy.options), [t.seed for t in tasks], dict(done or {})))
        recs = []
        for t in tasks:
            rec = {"seed": t.seed, "return": policy.options["planner"]["cost_budget"], "cost": 0.0}
            rec |= {"success": 1.0, "mean_speed": 20.0, "distance": 1.0, "density_level": "medium"}
            on_job(f"job{t.seed}", [rec])
            recs.append(rec)
        if len(calls) == 4:  # the sweep is stopped in its fourth (checkpoint, cell) run
            raise KeyboardInterrupt
        return recs

    monkeypatch.setattr(harness, "run_tasks", fake_run_tasks)
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        run_eval_sweep(spec, out, workers=1, progress=False)
    assert [c[1]["planner"]["cost_budget"] for c in calls] == [values[0], values[0], values[1], values[1]]
    assert [c[0] for c in calls] == [str(ckpts[0]), str(ckpts[1])] * 2
    assert all(c[2] == eval_seeds(2, 1) for c in calls)  # the validation bank, not the test bank
    calls.clear()
    records = run_eval_sweep(spec, out, workers=1, progress=False)  # run again: only what is missing
    assert len(calls) == 3 and len(calls[0][3]) == 2  # the stopped run's finished jobs are not run again
    rows = aggregate_cells(records)
    assert len(rows) == 3 and all(r["n_seeds"] == 2 and r["episodes"] == 4 for r in rows)
    assert sorted(r["AER_mean"] for r in rows) == pytest.approx(sorted(values))


def test_an_eval_sweep_refuses_training_keys_and_a_choice_on_the_test_bank(tmp_path):
    from .conftest import write_debug_checkpoint

    (tmp_path / "c").mkdir()
    ckpt = write_debug_checkpoint(tmp_path / "c", 1.0, {"vehicles_count": 6, "duration": 1.0})
    f = _eval_sweep_file(tmp_path, [ckpt])
    with pytest.raises(ConfigError, match=r"budget\.seed_bank is 0, the test bank"):
        load_spec(f, overrides={"budget": {"seed_bank": 0}})
    with pytest.raises(ConfigError, match="fixed by training"):
        load_spec(f, overrides={"grid": {"training.seed": [0, 1]}})
    with pytest.raises(ConfigError, match="fixed by training"):
        load_spec(f, overrides={"grid": {"ablation": ["full"]}})
    with pytest.raises(ConfigError, match=r"budget\.seed_bank"):
        load_spec(f, overrides={"budget": {"seed_bank": -1}})


def test_an_eval_sweep_runs_end_to_end_and_names_its_best_budget(tmp_path, capsys):
    import json

    from wmrmoe_ray.cli.main import main

    from .conftest import write_debug_checkpoint

    (tmp_path / "c").mkdir()
    ckpt = write_debug_checkpoint(tmp_path / "c", 1.0, {"vehicles_count": 6, "duration": 1.0})
    f = _eval_sweep_file(tmp_path, [ckpt], "smoke: {budget: {eval_episodes: 1}, search: {num_samples: 1}}\n")
    out = tmp_path / "out"
    args = ["tune", str(f), "--smoke", "--out", str(out), "--workers", "1", "--no-progress"]
    assert main(args) == 0
    meta = json.loads((out / "sweep.json").read_text())
    assert len(meta["best"]["front"]) == 1 and meta["best"]["best_cell"].startswith("planner.cost_budget=")
    assert "1 evaluation(s) of 1 checkpoint(s)" in capsys.readouterr().err
    assert main(args) == 2 and "--resume" in capsys.readouterr().err  # never silently rerun
    # the front, rebuilt from the sweep's outputs alone
    png = tmp_path / "front.png"
    assert main(["report", "front", str(out), "--plot", str(png)]) == 0
    table = capsys.readouterr().out
    assert png.stat().st_size > 1000 and "| best |" in table
    assert f"| {meta['best']['best_cell']} | 1 | 1 |" in table
    page = tmp_path / "page"
    assert main(["report", "html", str(out), "--out", str(page)]) == 0
    assert 'src="front-0.png"' in (page / "index.html").read_text() and (page / "front-0.png").exists()
    assert main(["report", "front", str(tmp_path / "nowhere")]) == 2
    assert "finished `wmrmoe tune` run" in capsys.readouterr().err
    bad = _eval_sweep_file(tmp_path, [ckpt], "grid: {planner.horizn: [3]}\n")
    assert main(["tune", str(bad), "--out", str(tmp_path / "o2")]) == 2
    assert "horizn" in capsys.readouterr().err


def test_cells_are_paired_against_the_reference_by_training_seed_and_episode():
    from wmrmoe_ray.report.sweep_table import paired_against, paired_markdown

    def rec(cell, seed, ep, ret, ok):
        return {
            "cell": cell,
            "density_level": "medium",
            "train_seed": seed,
            "seed": ep,
            "return": ret,
            "success": ok,
        }

    records = [rec("ablation=full", s, e, 100.0 + 10 * s + e, 1.0) for s in (0, 1) for e in range(4)]
    records += [rec("ablation=no_router", 0, e, 90.0 + e, 1.0 if e else 0.0) for e in range(4)]
    records += [rec("ablation=no_router", 1, e, 100.0 + e + (e % 2), 1.0) for e in range(4)]
    records += [rec("ablation=no_router", 2, e, 0.0, 0.0) for e in range(4)]  # no reference on seed 2
    (row,) = paired_against(records, "ablation=full")
    assert row["cell"] == "ablation=no_router" and [x["seed"] for x in row["per_seed"]] == [0, 1]
    assert row["per_seed"][0]["AER"] == pytest.approx(-10.0) and row["per_seed"][0]["AER_se"] == 0.0
    assert row["per_seed"][0]["SR"] == pytest.approx(-25.0) and row["per_seed"][1]["SR"] == 0.0
    assert row["per_seed"][1]["AER"] == pytest.approx(-9.5)
    assert row["AER_mean"] == pytest.approx(-9.75) and row["AER_std"] == pytest.approx(0.25)
    assert "| ablation=no_router | medium | 0: -10.0 ± 0.0, 1: -9.5 ± 0.3 | -9.8 ± 0.2 |" in "\n".join(
        paired_markdown([row])
    )
    with pytest.raises(ConfigError, match="reference 'ablation=fll' is not a cell"):
        load_spec(TUNE_DIR / "ablations.yaml", overrides={"reference": "ablation=fll"})


def test_an_interrupted_sweep_says_what_is_kept_and_how_to_go_on(monkeypatch, capsys):
    from wmrmoe_ray.cli.main import main
    from wmrmoe_ray.tune import command

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(command, "cmd_tune", interrupted)
    assert main(["tune", str(TUNE_DIR / "seeds.yaml")]) == 130
    err = capsys.readouterr().err
    assert "finished trials and evaluation groups are kept" in err and "--resume" in err
