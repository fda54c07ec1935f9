import json
import subprocess
import sys
import time

import pyarrow.parquet as pq
import pytest

from wmrmoe_ray.cli.main import main

TINY = ["--env-set", "vehicles_count=6", "--env-set", "duration=2.0"]


def run_cli(*args):
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "wmrmoe_ray.cli", *args], capture_output=True, text=True)
    return proc, time.perf_counter() - t0


@pytest.mark.parametrize(
    "args, message",
    [
        (["--density", "extreme"], "density='extreme' is unknown"),
        (["--env-set", "vehicle_count=3"], "unknown config key 'vehicle_count'.*'vehicles_count'"),
        (["--episodes", "0"], "--episodes 0"),
        (["--policy", "idm-mobill"], "unknown policy 'idm-mobill'.*'idm-mobil'"),
        (["--policy", "./no/such/checkpoint"], "does not exist"),
        (["--workers", "0"], "--workers 0"),
        (["--env-set", "reward.w_c=-1"], r"reward\.w_c=-1\.0 is out of range"),
        (["--policy-option", "v0=-3"], r"rule\.v0"),
        (["--address", "127.0.0.1:1"], "cannot reach a Ray cluster at 127.0.0.1:1"),
        (["--safety-layer", "rule"], "--safety-layer applies to trained checkpoints"),
        (["--safety-layer", "shield"], None),  # argparse: not a choice
    ],
)
def test_bad_input_fails_fast_with_a_clear_message(tmp_path, args, message, capsys):
    import re

    import ray

    base = {"--policy": "idm-mobil", "--episodes": "2", "--out": str(tmp_path / "out")}
    argv = ["eval"]
    for k, v in base.items():
        if k not in args:
            argv += [k, v]
    argv += args
    if message is None:
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2 and "invalid choice" in capsys.readouterr().err
        return
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert re.search(message, err), err
    assert not ray.is_initialized()
    assert not (tmp_path / "out").exists()


def test_earlier_results_are_never_overwritten(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.json").write_text('{"keep": true}')
    assert main(["eval", "--policy", "idm-mobil", "--episodes", "1", "--out", str(out), *TINY]) == 2
    assert "already holds results" in capsys.readouterr().err
    assert json.loads((out / "summary.json").read_text()) == {"keep": True}


@pytest.mark.ray
def test_eval_end_to_end_on_local_ray(tmp_path):
    out = tmp_path / "ev"
    proc, _ = run_cli(
        "eval",
        "--policy",
        "idm-mobil",
        "--density",
        "low,high",
        "--episodes",
        "3",
        "--workers",
        "2",
        "--out",
        str(out),
        "--no-progress",
        *TINY,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    table = pq.read_table(out / "episodes.parquet").to_pylist()
    assert len(table) == 6
    assert {r["density_level"] for r in table} == {"low", "high"}
    assert sorted({r["seed"] for r in table}) == [1_000_000_000, 1_000_000_001, 1_000_000_002]
    row = table[0]
    for key in (
        "policy",
        "return",
        "cost",
        "success",
        "crashed",
        "offroad",
        "mean_speed",
        "distance",
        "density_measured",
        "traffic_target_speed",
        "traffic_politeness",
        "simulator",
    ):
        assert key in row
    assert len(row["traffic_time_wanted"]) == 6
    for r in table:  # the reward's two terms (w_e = w_c = 1 by default) add up to the return
        assert r["return"] == pytest.approx(r["return_effi"] + r["return_comf"])
        assert r["return_comf"] <= 0.0
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == {"low", "high"}
    for level in summary.values():
        assert {"AER", "AEC", "SR", "AS", "ATD", "episodes", "density_measured"} <= set(level)
        assert level["episodes"] == 3
    assert "| Algorithm |" in (out / "summary.md").read_text()
    meta = json.loads((out / "run.json").read_text())
    assert meta["env_configs"]["low"]["vehicles_count"] == 6 and meta["simulator"] == ["fast"]
    # rerunning into the same directory is refused; --overwrite replaces
    again, _ = run_cli(
        "eval",
        "--policy",
        "random",
        "--density",
        "low",
        "--episodes",
        "1",
        "--out",
        str(out),
        "--no-progress",
        *TINY,
    )
    assert again.returncode == 2 and "--overwrite" in again.stderr
    assert len(pq.read_table(out / "episodes.parquet")) == 6
    again, _ = run_cli(
        "eval",
        "--policy",
        "random",
        "--density",
        "low",
        "--episodes",
        "1",
        "--out",
        str(out),
        "--no-progress",
        "--overwrite",
        *TINY,
    )
    assert again.returncode == 0, again.stderr[-2000:]
    assert len(pq.read_table(out / "episodes.parquet")) == 1


@pytest.mark.ray
def test_env_is_registered_inside_ray_workers(ray_local):
    @ray_local.remote
    def make_and_step():
        import gymnasium as gym

        import wmrmoe_ray  # noqa: F401

        env = gym.make("wmrmoe/HighwayCMDP-v0", density="medium", vehicles_count=3)
        obs, _ = env.reset(seed=0)
        return obs.shape, env.step(env.action_space.sample())[-1]["cost"] >= 0

    assert ray_local.get(make_and_step.remote()) == ((30,), True)


def test_the_safety_layer_option_reaches_a_checkpoint_and_labels_its_rows(tmp_path):
    from wmrmoe_ray.cli.eval import prepare_eval
    from wmrmoe_ray.cli.main import build_parser

    from .conftest import write_debug_checkpoint

    (tmp_path / "run").mkdir()
    ckpt = write_debug_checkpoint(tmp_path / "run", 0.0, {})
    for layer, label in [("rule", "+rule-safety-layer"), ("off", "+no-safety-layer")]:
        args = build_parser().parse_args(
            [
                "eval",
                "--policy",
                str(ckpt),
                "--episodes",
                "1",
                "--out",
                str(tmp_path / layer),
                "--safety-layer",
                layer,
            ]
        )
        spec = prepare_eval(args)["policy"]
        assert spec.options == {"safety": {"layer": layer}} and spec.label.endswith(label)
        assert spec.build_batch(prepare_eval(args)["configs"][0]).cfg.safety.layer == layer
    args = build_parser().parse_args(
        ["eval", "--policy", str(ckpt), "--episodes", "1", "--out", str(tmp_path / "x")]
    )
    spec = prepare_eval(args)["policy"]
    assert (
        spec.label == "wm-rmoe:run"
        and spec.build_batch(prepare_eval(args)["configs"][0]).cfg.safety.layer == "off"
    )


def _comparable(records):
    drop = {"host", "node_id", "wall_s"}  # where and how fast, not what happened
    return [{k: v for k, v in r.items() if k not in drop} for r in records]


@pytest.mark.ray
def test_a_killed_eval_actor_reruns_its_episodes_and_the_records_are_unchanged(ray_local, tmp_path):
    import os

    from wmrmoe_ray.envs.config import CMDPConfig
    from wmrmoe_ray.eval.harness import EpisodeWorker, make_tasks, run_tasks
    from wmrmoe_ray.eval.policies import resolve

    marker = str(tmp_path / "killed")

    class DyingOnce(EpisodeWorker):  # its process dies in the middle of one episode, once
        def run(self, task):
            if task.index == 1 and not os.path.exists(marker):
                open(marker, "w").close()
                os._exit(1)
            return super().run(task)

    cfg = CMDPConfig.from_dict({"vehicles_count": 6, "duration": 2.0})
    tasks = make_tasks([cfg], 4, 0)
    policy = resolve("idm-mobil")
    seen = []
    disturbed = run_tasks(
        policy, tasks, 2, progress=False, worker_cls=DyingOnce, on_job=lambda k, r: seen.append(k)
    )
    assert os.path.exists(marker)
    clean = run_tasks(policy, tasks, 2, progress=False)
    assert _comparable(disturbed) == _comparable(clean)
    assert len(seen) == 4 and len(set(seen)) == 4  # each job reported once, when it finished


@pytest.mark.ray
def test_an_interrupted_eval_resumes_and_gives_an_undisturbed_runs_records(tmp_path):
    import os

    args = ["eval", "--policy", "idm-mobil", "--episodes", "6", "--workers", "1", "--no-progress", *TINY]
    out = tmp_path / "ev"
    # interrupted as by Ctrl-C once 2 of the 6 episodes are written (the CLI's fault injection:
    # a signal sent from here raced with episodes that take milliseconds)
    env = {**os.environ, "WMRMOE_FAULT_INTERRUPT_EVAL_AFTER": "2"}
    first = subprocess.run(
        [sys.executable, "-m", "wmrmoe_ray.cli", *args, "--out", str(out)],
        capture_output=True,
        text=True,
        env=env,
    )
    assert first.returncode == 130 and "--resume" in first.stderr, first.stderr[-2000:]
    partial = out / "episodes.partial.jsonl"
    kept = len(partial.read_text().splitlines())
    assert kept == 2 and not (out / "episodes.parquet").exists(), kept
    again, _ = run_cli(*args, "--out", str(out))
    assert again.returncode == 2 and "--resume" in again.stderr  # never silently restarts
    resumed, _ = run_cli(*args, "--out", str(out), "--resume")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert f"{kept} finished episode(s) kept" in resumed.stderr
    assert not partial.exists()
    clean, _ = run_cli(*args, "--out", str(tmp_path / "clean"))
    assert clean.returncode == 0, clean.stderr[-3000:]
    a = pq.read_table(out / "episodes.parquet").to_pylist()
    b = pq.read_table(tmp_path / "clean" / "episodes.parquet").to_pylist()
    assert _comparable(a) == _comparable(b)
    other = tmp_path / "other"  # an interrupted evaluation of something else
    other.mkdir()
    (other / "episodes.partial.jsonl").write_text("")
    (other / "episodes.partial.json").write_text('{"episodes": 7}')
    changed, _ = run_cli(*args, "--out", str(other), "--resume")
    assert changed.returncode == 2 and "differ from those of the evaluation interrupted" in changed.stderr
    nothing, _ = run_cli(*args, "--out", str(tmp_path / "none"), "--resume")
    assert nothing.returncode == 2 and "no interrupted evaluation" in nothing.stderr
