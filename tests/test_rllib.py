"""RLlib adapters: compilation, weight and lambda sync, save/load, resume (debug preset)."""

import json
import shutil
import subprocess
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

pytestmark = pytest.mark.ray

ENV = {"vehicles_count": 6, "duration": 3.0}


def build(preset_overrides=None, runners=1, envs=1, cpus_per_runner=1, **training):
    from wmrmoe_ray.rllib.algorithm import WMRMoEConfig

    cfg = (
        WMRMoEConfig()
        .environment("wmrmoe/HighwayCMDP-v0", env_config=ENV)
        .env_runners(
            num_env_runners=runners,
            num_envs_per_env_runner=envs,
            rollout_fragment_length=20,
            num_cpus_per_env_runner=cpus_per_runner,
        )
        .training(preset="debug", method=preset_overrides or {}, **training)
        .debugging(log_level="ERROR")
    )
    return cfg.build_algo()


def learner_module(algo):
    return algo.learner_group._learner.module["default_policy"].unwrapped()


@pytest.fixture(scope="module")
def trained(ray_local):
    # lambda starts away from 0 and moves fast, so that a stale copy on the runner would show;
    # the planner acts after the shortest prefill (one sequence) and four sequences are replayed
    # per update, so that the last update's batch holds planned steps and logs the router's loss
    # (a batch drawn from prefill steps alone logs no router/ metrics; with the debug preset's
    # 16-step prefill and two sequences that happened by chance in CI)
    algo = build(
        {
            "lagrange": {"init": 0.5, "lr": 1.0},
            "world_model": {"batch_size": 4},
            "training": {"prefill_steps": 8, "planner_start_steps": 8, "router_start_steps": 8},
        }
    )
    results = [algo.train() for _ in range(2)]
    yield algo, results
    algo.stop()


def test_compiles_and_reports_namespaced_metrics(trained):
    _, results = trained
    last = results[-1]
    learner = last["learners"]["default_policy"]
    for prefix in ("wm/", "actor/", "critic/", "lagrange/", "router/"):
        assert any(k.startswith(prefix) for k in learner), f"no {prefix} metrics: {sorted(learner)}"
    runners = last["env_runners"]
    assert any(k.startswith("env/") for k in runners) and any(k.startswith("planner/") for k in runners)
    assert last["wmrmoe/learner_updates"] > 0 and last["wmrmoe/env_steps"] == 40
    assert np.isfinite(learner["wm/loss"])
    # sequential sampling: the runners sample only while the driver waits, so their fraction is at
    # most the driver's (over a span that also counts the time between iterations)
    util = last["wmrmoe/runner_utilisation"]
    assert 0.0 < util <= last["wmrmoe/sampling_utilisation"] + 1e-9, last


def test_the_dual_step_can_read_the_cost_critic_on_the_episodes_first_states(ray_local):
    algo = build(
        {
            "lagrange": {"init": 0.5, "lr": 1.0},
            "world_model": {"batch_size": 4},
            "training": {
                "prefill_steps": 8,
                "planner_start_steps": 8,
                "router_start_steps": 8,
                "lagrange_source": "episode_starts",
            },
        }
    )
    try:
        learner = [algo.train() for _ in range(2)][-1]["learners"]["default_policy"]
    finally:
        algo.stop()
    # J_c(pi) = mean cost value on the replayed is_first states: what the dual step used
    assert "critic/cost_value_episode_start" in learner, sorted(learner)
    assert learner["lagrange/cost_estimate"] == pytest.approx(learner["critic/cost_value_episode_start"])
    assert learner["critic/cost_value_episode_start"] != pytest.approx(learner["critic/cost_value_start"])


def test_env_runners_warm_the_planner_when_their_env_is_created(trained):
    algo, _ = trained
    warm = algo.env_runner_group.foreach_env_runner(lambda r: r.module.warm_seconds, local_env_runner=False)
    assert warm and all(w > 0 for w in warm), warm


def test_warming_the_planner_changes_no_later_action():
    """The warm-up plans on its own generator: the module's random stream and actions are as
    without it."""
    from ray.rllib.core.columns import Columns

    from wmrmoe_ray.core.config import MethodConfig
    from wmrmoe_ray.core.layout import DEFAULT_LAYOUT
    from wmrmoe_ray.rllib.module import WMRMoERLModule

    def actions(warm):
        torch.manual_seed(0)  # the same initial weights
        m = WMRMoERLModule(model_config={"method": MethodConfig.from_preset("debug").to_dict()})
        m.set_seed(7)
        if warm:
            m.warm_planner(torch.zeros(3, DEFAULT_LAYOUT.obs_dim))
        state = {k: torch.as_tensor(np.stack([v] * 3)) for k, v in m.get_initial_state().items()}
        obs = torch.linspace(-1, 1, 3 * DEFAULT_LAYOUT.obs_dim).reshape(3, -1)
        batch = {Columns.OBS: obs, Columns.STATE_IN: state, "is_first": torch.ones(3)}
        out = m._act(batch, mode="plan", noise=0.0)
        return out[Columns.ACTIONS], m.generator_state(), m.act_calls

    (a0, g0, c0), (a1, g1, c1) = actions(False), actions(True)
    assert torch.equal(a0, a1) and torch.equal(g0, g1) and c0 == c1 == 1


def test_episode_metrics_average_router_weights_and_elite_shares_over_planned_steps():
    """The callbacks' per-episode means (a fake episode: deterministic, unlike which episodes a
    short training run happens to finish)."""
    from wmrmoe_ray.rllib.callbacks import WMRMoECallbacks

    steps = [  # (planned, router weights, elite shares)
        (0.0, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
        (1.0, [0.2, 0.5, 0.3], [0.1, 0.6, 0.3]),
        (1.0, [0.4, 0.3, 0.3], [0.3, 0.4, 0.3]),
    ]

    class Episode:
        def __init__(self):
            self.custom_data, self.t = {}, 0

        def get_infos(self, i):
            return {"cost": 0.5, "speed": 20.0}

        def get_extra_model_outputs(self, key, i):
            planned, w, share = steps[self.t]
            return {"trace_planned": planned, "trace_router_weights": w, "trace_elite_share": share}.get(
                key, 0.0
            )

    class Logger:
        def __init__(self):
            self.values = {}

        def log_value(self, key, value, **kwargs):
            self.values[key] = value

    cb, ep, log = WMRMoECallbacks(), Episode(), Logger()
    for t in range(3):
        ep.t = t
        cb.on_episode_step(episode=ep)
    cb.on_episode_end(episode=ep, metrics_logger=log)
    assert log.values["planner/w_rl"] == pytest.approx(0.3) and log.values[
        "planner/elite_rl"
    ] == pytest.approx(0.2)
    assert log.values["planner/elite_memory"] == pytest.approx(0.5)
    assert log.values["planner/planned_frac"] == pytest.approx(2 / 3)


def test_runner_weights_and_lambda_equal_the_learners(trained):
    algo, _ = trained
    learner_state = learner_module(algo).get_state()
    runner_states = algo.env_runner_group.foreach_env_runner(
        lambda r: r.module.get_state(), local_env_runner=False
    )
    assert len(runner_states) == 1
    runner_state = runner_states[0]
    lam = float(learner_state["lagrange_lambda"])
    assert lam != 0.5  # it moved during training ...
    assert float(runner_state["lagrange_lambda"]) == lam  # ... and the runner has the new value
    assert set(runner_state) == set(learner_state)
    for key, value in learner_state.items():
        np.testing.assert_array_equal(np.asarray(runner_state[key]), np.asarray(value), err_msg=key)


def _actions(module, seed):
    module.set_seed(seed)
    gen = np.random.default_rng(0)
    obs = torch.as_tensor(gen.uniform(-0.5, 0.5, size=(3, 1, 30)), dtype=torch.float32)
    init = module.get_initial_state()
    state = {k: torch.as_tensor(np.stack([v] * 3)) for k, v in init.items()}
    out = module._forward_inference({"obs": obs, "state_in": state, "is_first": torch.ones(3, 1)})
    return out["actions"].numpy()


def test_save_then_load_gives_identical_actions(trained, tmp_path):
    from ray.rllib.algorithms.algorithm import Algorithm

    algo, _ = trained
    path = tmp_path / "ckpt"
    algo.save_to_path(str(path))
    restored = Algorithm.from_checkpoint(str(path))
    try:
        a = _actions(learner_module(algo), seed=3)
        b = _actions(learner_module(restored), seed=3)
        np.testing.assert_array_equal(a, b)
        assert not np.array_equal(a, _actions(learner_module(restored), seed=4))  # seeds matter
        assert restored._env_steps == algo._env_steps and restored.iteration == algo.iteration
    finally:
        restored.stop()


def test_train_resume_continues_counters_lambda_and_curve(tmp_path):
    out = tmp_path / "run"
    common = [
        "-m",
        "wmrmoe_ray.cli",
        "train",
        "--preset",
        "debug",
        "--num-env-runners",
        "1",
        "--rollout-fragment-length",
        "20",
        "--env-set",
        "vehicles_count=6",
        "--env-set",
        "duration=3.0",
        "--out",
        str(out),
        "--quiet",
        "--method-set",
        "lagrange.init=0.5",
        "--method-set",
        "lagrange.lr=1.0",
    ]
    first = subprocess.run(
        [sys.executable, *common, "--stop-env-steps", "60"], capture_output=True, text=True
    )
    assert first.returncode == 0, first.stderr[-3000:]
    rows1 = pq.read_table(out / "results.parquet").to_pylist()
    policy1 = torch.load(out / "checkpoint" / "wmrmoe_policy.pt", weights_only=True)
    lam1 = float(policy1["state_dict"]["lagrange_lambda"])
    assert lam1 == pytest.approx(rows1[-1]["lambda"])
    again = subprocess.run(
        [sys.executable, *common, "--stop-env-steps", "100"], capture_output=True, text=True
    )
    assert again.returncode == 2 and "--resume" in again.stderr  # never silently restarts
    second = subprocess.run(
        [sys.executable, *common, "--stop-env-steps", "100", "--resume"], capture_output=True, text=True
    )
    assert second.returncode == 0, second.stderr[-3000:]
    rows = pq.read_table(out / "results.parquet").to_pylist()
    assert [r["iteration"] for r in rows] == list(range(1, len(rows) + 1))

    def nan_none(rs):
        return [{k: (None if isinstance(v, float) and np.isnan(v) else v) for k, v in r.items()} for r in rs]

    assert nan_none(rows[: len(rows1)]) == nan_none(rows1)  # the earlier curve is kept
    steps = [r["env_steps"] for r in rows]
    assert steps == sorted(steps) and steps[len(rows1)] == steps[len(rows1) - 1] + 20 and steps[-1] == 100
    updates = [r["learner_updates"] for r in rows]
    assert updates[len(rows1)] >= updates[len(rows1) - 1]  # counters continue, not restart
    assert json.loads((out / "config.json").read_text())["preset"] == "debug"
    placement = json.loads((out / "placement.json").read_text())  # one entry per start
    assert [p["started_at_env_steps"] for p in placement] == [0, 60]
    assert [r["worker_index"] for r in placement[-1]["env_runners"]] == [1]
    assert placement[-1]["env_runners"][0]["pid"] != placement[0]["env_runners"][0]["pid"]
    assert "env runner(s) on 1 of 1 node(s)" in second.stderr
    # the two newest checkpoints are kept (60 and 100 steps); a save cut between its renames (the
    # rows of 100 steps written, the 60-step one renamed to checkpoint.prev, checkpoint.tmp not
    # yet renamed) resumes from checkpoint.prev, and the rows trained after it are dropped and
    # trained again: no duplicate, no gap
    prev, tmp = out / "checkpoint.prev", out / "checkpoint.tmp"
    assert (out / "checkpoint").is_dir() and prev.is_dir()
    shutil.rmtree(out / "checkpoint")
    tmp.mkdir()
    third = subprocess.run(
        [sys.executable, *common, "--stop-env-steps", "120", "--resume"], capture_output=True, text=True
    )
    assert third.returncode == 0, third.stderr[-3000:]
    assert "is missing (a save was interrupted); resuming from the one before it" in third.stderr
    assert "dropped" in third.stderr
    rows3 = pq.read_table(out / "results.parquet").to_pylist()
    assert [r["iteration"] for r in rows3] == list(range(1, len(rows3) + 1))
    assert rows3[-1]["env_steps"] == 120
    # a checkpoint changed after it was written is refused before its pickled state is loaded
    state = next(p for p in (out / "checkpoint").rglob("*.pkl"))
    state.write_bytes(state.read_bytes() + b"\x00")
    tampered = subprocess.run(
        [sys.executable, *common, "--stop-env-steps", "140", "--resume"], capture_output=True, text=True
    )
    assert tampered.returncode == 2 and "SHA-256 mismatch" in tampered.stderr, tampered.stderr[-2000:]
    assert "Traceback" not in tampered.stderr
    # bad resume input is refused before Ray starts
    bad = subprocess.run(
        [
            sys.executable,
            *common[:-4],
            "--stop-env-steps",
            "120",
            "--resume",
            "--method-set",
            "planner.horizon=4",
        ],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and "differs" in bad.stderr


def test_corrupt_checkpoint_is_refused(tmp_path):
    from wmrmoe_ray.cli.main import main

    run = tmp_path / "run"
    (run / "checkpoint").mkdir(parents=True)
    (run / "config.json").write_text("{}")
    (run / "checkpoint" / "wmrmoe_policy.pt").write_bytes(b"not a torch file")
    rc = main(["train", "--preset", "debug", "--stop-env-steps", "10", "--out", str(run), "--resume"])
    assert rc == 2
    rc = main(["eval", "--policy", str(run / "checkpoint"), "--episodes", "1", "--out", str(tmp_path / "ev")])
    assert rc == 2


def test_overlap_sampling_keeps_every_runner_sampling(ray_local):
    """Pipelined sampling: after each iteration every runner already samples its next fragment."""
    from wmrmoe_ray.rllib.algorithm import SAMPLE_TAG

    # half a CPU each: the module fixture's runner holds one of the test runtime's two
    algo = build(runners=2, cpus_per_runner=0.5, overlap_sampling=True)
    try:
        manager = algo.env_runner_group._worker_manager
        steps = []
        for _ in range(4):
            result = algo.train()
            steps.append(result["wmrmoe/env_steps"])
            assert manager.num_outstanding_async_reqs(SAMPLE_TAG) == 2  # one fragment in flight per runner
        gained = np.diff([0, *steps])
        assert all(g > 0 and g % 20 == 0 for g in gained), steps  # whole fragments, every iteration
        assert result["wmrmoe/learner_updates"] > 0
        assert 0.0 < result["wmrmoe/sampling_utilisation"] <= 1.0
        # the runners' own clock is a fraction too; which of the two is larger is a timing, not a
        # property (idle it read 0.54 / 0.57 against the driver's 0.29 / 0.33, two runners and the
        # learner on two cores; under a training run's load 0.780 against 0.789), so the pipelining
        # is checked above by the requests in flight, not by comparing clocks
        assert 0.0 < result["wmrmoe/runner_utilisation"] <= 1.0, result
        calls = algo.env_runner_group.foreach_env_runner(lambda r: r.module.act_calls, local_env_runner=False)
        assert len(calls) == 2 and min(calls) >= 20, calls  # both runners delivered fragments
    finally:
        algo.stop()


def test_runners_get_the_global_env_step_count_without_a_state_sync(ray_local, tmp_path):
    """No blocking connector-state sync (it stalls pipelined sampling); the runners still get the
    global env-step count (their planner-start clock), not their own share of it."""
    algo = build(runners=2, cpus_per_runner=0.5)
    try:
        assert algo.config._dont_auto_sync_env_runner_states is True
        for _ in range(2):
            steps = algo.train()["wmrmoe/env_steps"]
        seen = algo.env_runner_group.foreach_env_runner(
            lambda r: r.num_env_steps_sampled_lifetime, local_env_runner=False
        )
        assert steps == 80 and seen == [steps, steps], (steps, seen)
        path = algo.save_to_path(str(tmp_path / "ckpt"))
    finally:
        algo.stop()
    resumed = build(runners=2, cpus_per_runner=0.5)
    try:
        resumed.restore_from_path(path)  # fresh runners, before their first fragment
        seen = resumed.env_runner_group.foreach_env_runner(
            lambda r: r.num_env_steps_sampled_lifetime, local_env_runner=False
        )
        assert seen == [80, 80], seen
    finally:
        resumed.stop()


def test_a_long_learner_catch_up_reports_its_progress_in_tenths(ray_local, monkeypatch):
    from wmrmoe_ray.rllib.algorithm import WMRMoE

    monkeypatch.setattr(WMRMoE, "CATCH_UP_REPORT", 10)
    # half a CPU: the module fixture's runner holds one of the test runtime's two
    algo = build({"training": {"prefill_steps": 16, "training_ratio": 16.0}}, cpus_per_runner=0.5)
    try:
        messages: list[str] = []
        algo.progress = messages.append
        for _ in range(5):  # until the replay holds a full sequence: the catch-up
            result = algo.train()
            if result["wmrmoe/updates_this_iter"] > 0:
                break
        owed = int(result["wmrmoe/updates_this_iter"])
        assert owed >= 10, result["wmrmoe/env_steps"]
        assert len(messages) == 10 and messages[-1].startswith(f"learner catch-up: {owed}/{owed} updates")
        assert all(" s left)" in m for m in messages)
        monkeypatch.setattr(WMRMoE, "CATCH_UP_REPORT", 10_000)
        messages.clear()
        algo.train()
        assert messages == []  # the updates of an ordinary iteration are not reported
    finally:
        algo.stop()


def test_planner_training_ratio_sets_the_updates_after_the_planner_starts(ray_local):
    # debug B x T = 16: ratio 16 is one update per env step before the start, 48 three after it
    method = {"training": {"prefill_steps": 16, "planner_start_steps": 40, "training_ratio": 16.0}}
    method["training"]["planner_training_ratio"] = 48.0
    algo = build(method, cpus_per_runner=0.5)
    try:
        counts = []
        for _ in range(3):  # 20 env steps per iteration: 20, 40, 60
            result = algo.train()
            counts.append((int(result["wmrmoe/env_steps"]), int(result["wmrmoe/learner_updates"])))
        # the learner catches up to what is owed: 40 x 1 + 20 x 3 (one ratio throughout: 60)
        assert counts[-1] == (60, 100), counts
    finally:
        algo.stop()


def test_overlap_sampling_without_remote_runners_samples_sequentially(ray_local):
    """num_env_runners=0: nothing to pipeline; the local runner samples one fragment per iteration."""
    algo = build(runners=0, overlap_sampling=True)
    try:
        steps = [algo.train()["wmrmoe/env_steps"] for _ in range(2)]
        assert steps == [20, 40], steps
    finally:
        algo.stop()


def test_train_command_pipelines_by_default():
    from wmrmoe_ray.cli.main import build_parser
    from wmrmoe_ray.core.config import MethodConfig
    from wmrmoe_ray.envs.config import CMDPConfig
    from wmrmoe_ray.training import build_config

    base = ["train", "--preset", "debug", "--stop-env-steps", "10", "--out", "unused"]
    parser = build_parser()
    method, env_cfg = MethodConfig.from_preset("debug"), CMDPConfig()
    on = build_config(method, env_cfg, parser.parse_args(base))
    off = build_config(method, env_cfg, parser.parse_args([*base, "--no-overlap-sampling"]))
    assert on.overlap_sampling is True and off.overlap_sampling is False


def test_train_command_runs_the_learner_on_one_torch_thread_by_default(tmp_path, capsys):
    from wmrmoe_ray.cli.main import build_parser, main
    from wmrmoe_ray.core.config import MethodConfig
    from wmrmoe_ray.envs.config import CMDPConfig
    from wmrmoe_ray.training import build_config

    base = ["train", "--preset", "debug", "--stop-env-steps", "10", "--out", str(tmp_path / "run")]
    parser = build_parser()
    method, env_cfg = MethodConfig.from_preset("debug"), CMDPConfig()

    def threads(*extra):
        return build_config(method, env_cfg, parser.parse_args([*base, *extra])).learner_threads

    assert threads() == 1
    assert threads("--learner-threads", "3") == 3
    assert threads("--learner-threads", "0") is None  # torch's default
    assert main([*base, "--learner-threads", "-1"]) == 2  # refused before Ray starts, nothing written
    assert "--learner-threads -1" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_learner_threads_are_validated_and_set_in_the_learners_process(ray_local):
    from wmrmoe_ray.rllib.algorithm import WMRMoEConfig

    for bad in (0, -2, 1.5, True):
        cfg = WMRMoEConfig().training(preset="debug", learner_threads=bad)
        with pytest.raises(ValueError, match="learner_threads"):
            cfg.validate()
    before = torch.get_num_threads()
    target = 3 if before != 3 else 2
    algo = build(runners=0, learner_threads=target)  # local learner: this process
    try:
        assert torch.get_num_threads() == target
    finally:
        algo.stop()
        torch.set_num_threads(before)


def test_envs_of_one_runner_plan_in_one_batched_call(ray_local):
    """``--num-envs-per-runner E``: one Agent.step plans for all E envs; every env's episodes
    carry their own plan traces and reach the learner."""
    # half a CPU: the module fixture's runner holds one of the test runtime's two
    planner_from_8 = {"training": {"prefill_steps": 8, "planner_start_steps": 8, "router_start_steps": 8}}
    algo = build(planner_from_8, envs=2, cpus_per_runner=0.5)
    try:
        first = algo.train()
        assert first["wmrmoe/env_steps"] >= 40  # 20 steps in each of the two envs (RLlib may add one)
        assert algo.train()["wmrmoe/learner_updates"] > 0

        def sample(r):
            calls = r.module.act_calls
            eps = r.sample()
            planned = [np.asarray(e.get_extra_model_outputs("trace_planned")) for e in eps]
            return r.module.act_calls - calls, [len(e) for e in eps], planned

        ((calls, lengths, planned),) = algo.env_runner_group.foreach_env_runner(
            sample, local_env_runner=False
        )
        assert sum(lengths) >= 40 and len(lengths) >= 2, lengths  # chunks of both envs' episodes
        # one batched plan per vector step, not one per env: every call acts for both envs, except
        # for an env that is resetting after its episode ended (at most one step per episode)
        assert 2 * calls <= sum(lengths) + len(lengths) < 2 * sum(lengths), (calls, lengths)
        assert all(len(p) == n and p.all() for p, n in zip(planned, lengths, strict=True))
    finally:
        algo.stop()


def test_a_crash_between_the_renames_of_a_save_leaves_a_checkpoint(tmp_path, monkeypatch):
    """save_checkpoint cut after the newest was renamed away: resume_checkpoint finds the previous."""
    from pathlib import Path

    from wmrmoe_ray import training

    class FakeAlgo:
        n = 0

        def save_to_path(self, path):
            FakeAlgo.n += 1
            Path(path).mkdir(parents=True)
            (Path(path) / "marker").write_text(str(FakeAlgo.n))

    def check(ckpt, trust=False):
        if not (ckpt / "marker").is_file():
            raise training.UsageError(f"--resume: no checkpoint at {ckpt}")

    monkeypatch.setattr(training, "_check_checkpoint", check)
    ckpt = tmp_path / "checkpoint"
    for _ in range(3):
        training.save_checkpoint(FakeAlgo(), ckpt)
    prev = tmp_path / "checkpoint.prev"
    assert (ckpt / "marker").read_text() == "3" and (prev / "marker").read_text() == "2"
    real_rename = Path.rename

    def cut(self, target):  # the crash: the second rename (tmp -> checkpoint) never happens
        if self.name == "checkpoint.tmp":
            raise KeyboardInterrupt
        return real_rename(self, target)

    monkeypatch.setattr(Path, "rename", cut)
    with pytest.raises(KeyboardInterrupt):
        training.save_checkpoint(FakeAlgo(), ckpt)
    assert not ckpt.exists()
    chosen = training.resume_checkpoint(ckpt)
    assert chosen == prev and (chosen / "marker").read_text() == "3"
    monkeypatch.setattr(Path, "rename", real_rename)
    training.save_checkpoint(FakeAlgo(), ckpt)  # the next save recovers the rotation
    assert (ckpt / "marker").read_text() == "5" and (prev / "marker").read_text() == "3"
    shutil.rmtree(ckpt)
    shutil.rmtree(prev)
    with pytest.raises(training.UsageError, match="no checkpoint"):
        training.resume_checkpoint(ckpt)


def test_rows_after_the_checkpoint_are_dropped_on_resume():
    from wmrmoe_ray.training import rows_up_to

    rows = [{"iteration": float(i)} for i in range(1, 6)]
    kept, dropped = rows_up_to(rows, 3)
    assert [r["iteration"] for r in kept] == [1.0, 2.0, 3.0] and dropped == 2
    assert rows_up_to(rows, 5) == (rows, 0)


def _train_until_iterations(out, extra, iterations, sigint_ignored):
    """Start ``wmrmoe train`` (debug preset) and read its progress until ``iterations`` lines."""
    import signal

    cmd = [
        sys.executable,
        "-m",
        "wmrmoe_ray.cli",
        "train",
        "--preset",
        "debug",
        "--num-env-runners",
        "1",
        "--rollout-fragment-length",
        "20",
        "--env-set",
        "vehicles_count=6",
        "--env-set",
        "duration=3.0",
        "--stop-env-steps",
        "100000",
        "--out",
        str(out),
        *extra,
    ]

    def ignore_sigint():  # what a background start (`nohup ... &`) leaves the process with
        signal.signal(signal.SIGINT, signal.SIG_IGN)

    proc = subprocess.Popen(
        cmd,
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        text=True,
        preexec_fn=ignore_sigint if sigint_ignored else None,
    )
    seen, lines = 0, []
    for line in proc.stderr:
        lines.append(line)
        if line.startswith("iter "):
            seen += 1
            if seen >= iterations:
                return proc, lines
    raise AssertionError("training ended early:\n" + "".join(lines[-40:]))


def test_sigterm_and_an_ignored_sigint_end_training_with_a_checkpoint(tmp_path):
    import signal

    out = tmp_path / "run"
    proc, _ = _train_until_iterations(out, [], 2, sigint_ignored=True)
    try:
        proc.send_signal(signal.SIGINT)  # reaches the run although the start left SIGINT ignored
        assert proc.wait(timeout=120) == 130
    finally:
        proc.kill()  # no-op once it has exited; ends a run that ignored the signal
    rest = proc.stderr.read()
    assert "interrupted; checkpoint and results saved" in rest
    rows = pq.read_table(out / "results.parquet").to_pylist()
    policy = torch.load(out / "checkpoint" / "wmrmoe_policy.pt", weights_only=True)
    assert len(rows) >= 2 and policy["state_dict"]
    proc, _ = _train_until_iterations(out, ["--resume"], 1, sigint_ignored=False)
    try:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=120) == 130
    finally:
        proc.kill()
    rows2 = pq.read_table(out / "results.parquet").to_pylist()
    assert len(rows2) > len(rows)
    assert [r["iteration"] for r in rows2] == list(range(1, len(rows2) + 1))
    # SIGKILL (nothing saved on the way out), then --resume: rows, counters and lambda continue
    # from the last checkpoint without a gap or a duplicate
    proc, _ = _train_until_iterations(out, ["--resume", "--checkpoint-every", "2"], 3, sigint_ignored=False)
    proc.kill()
    proc.wait(timeout=60)
    rows3 = pq.read_table(out / "results.parquet").to_pylist()
    saved = torch.load(out / "checkpoint" / "wmrmoe_policy.pt", weights_only=True)
    proc, lines = _train_until_iterations(out, ["--resume"], 1, sigint_ignored=False)
    try:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=120) == 130
    finally:
        proc.kill()
    # the killed run's last checkpoint: the iteration before the resumed run's first (a kill between
    # a row and its checkpoint leaves rows after the checkpoint, which the resume drops)
    first = next(int(line.split("|")[0].split()[1]) for line in lines if line.startswith("iter "))
    kept = first - 1
    assert 1 <= kept <= len(rows3)
    rows4 = pq.read_table(out / "results.parquet").to_pylist()
    assert [r["iteration"] for r in rows4] == list(range(1, len(rows4) + 1))
    assert len(rows4) > kept  # the resumed run added rows after the checkpoint's
    assert [r["env_steps"] for r in rows4[:kept]] == [r["env_steps"] for r in rows3[:kept]]
    steps = [r["env_steps"] for r in rows4]
    assert steps == sorted(steps) and len(set(steps)) == len(steps)  # no gap, no duplicate
    # the counters go on from the checkpoint the killed run left
    assert rows4[kept]["learner_updates"] >= rows3[kept - 1]["learner_updates"]
    assert rows4[kept]["env_steps"] > rows3[kept - 1]["env_steps"]
    assert float(saved["state_dict"]["lagrange_lambda"]) == pytest.approx(rows3[kept - 1]["lambda"])


def test_a_non_finite_loss_skips_the_update_and_a_run_of_them_stops_training(ray_local):
    from wmrmoe_ray.rllib.learner import NonFiniteLossError

    algo = build(
        {
            "world_model": {"batch_size": 2},
            "training": {"prefill_steps": 8, "planner_start_steps": 8, "max_nonfinite_updates": 3},
        }
    )
    try:
        mod = learner_module(algo)
        real_loss = mod.world_model.loss
        calls = {"n": 0, "nan_from": 10**9}

        def loss(batch):
            total, metrics, posts = real_loss(batch)
            calls["n"] += 1
            if calls["n"] >= calls["nan_from"]:
                total = total * float("nan")
            return total, metrics, posts

        mod.world_model.loss = loss
        for _ in range(5):  # until an episode has ended (the replay takes finished episodes) and updates ran
            first = algo.train()
            if first["wmrmoe/learner_updates"] > 0:
                break
        assert first["wmrmoe/learner_updates"] > 0
        assert first["learners"]["default_policy"]["learner/skipped_updates"] == 0
        calls["nan_from"] = calls["n"] + 1  # every later update's world-model loss is NaN
        before = {k: v.clone() for k, v in mod.state_dict().items()}
        lam = float(mod.lagrange_lambda)
        with pytest.raises(NonFiniteLossError, match=r"3 learner updates in a row.*world_model"):
            for _ in range(20):
                result = algo.train()
                assert result["learners"]["default_policy"]["learner/skipped_updates"] >= 1
        after = mod.state_dict()
        changed = [k for k in before if not torch.equal(before[k], after[k])]
        assert changed == [], changed  # nothing applied: weights, targets and lambda as they were
        assert float(mod.lagrange_lambda) == lam
    finally:
        algo.stop()


def _runner_actor(algo, rid):
    return algo.env_runner_group._worker_manager._actors[rid]


def test_a_killed_env_runner_is_restarted_and_samples_again(ray_local):
    import time

    import ray

    algo = build(runners=2, cpus_per_runner=0.5, overlap_sampling=True)
    try:
        for _ in range(3):
            algo.train()
        group = algo.env_runner_group
        victim = group.healthy_env_runner_ids()[0]
        orphans = {i for i, src in algo.stager._source.items() if src[0] == victim}
        ray.kill(_runner_actor(algo, victim), no_restart=False)  # Ray restarts the process
        t0 = time.time()
        back = None
        while time.time() - t0 < 60:
            result = algo.train()  # never hangs: the other runner samples meanwhile
            if result["wmrmoe/runner_restarts"] >= 1:  # its new process returned a fragment
                back = time.time() - t0
                break
        # well inside RLlib's default 60 s restart delay; the idle figure (docs/TRAINING.md "Env
        # runner faults") is measured, not asserted: a loaded 2-core machine doubles it
        assert back is not None and back < 40.0, back
        print(f"killed env runner sampling again after {back:.1f} s")
        assert not orphans & set(algo.stager._staged)  # its unfinished episodes dropped, not committed
        assert result["wmrmoe/runner_restarts"] >= 1
        assert group.num_healthy_remote_env_runners() == 2
    finally:
        algo.stop()


def test_a_hung_env_runner_is_timed_out_and_restarted(ray_local):
    import time

    algo = build(runners=2, cpus_per_runner=0.5, overlap_sampling=True, sample_hang_timeout_s=3.0)
    try:
        algo.train()
        group = algo.env_runner_group
        victim = group.healthy_env_runner_ids()[0]

        def hang(runner):
            def sample(*a, **k):
                time.sleep(3600)

            runner.sample = sample

        group.foreach_env_runner(hang, remote_worker_ids=[victim], local_env_runner=False)
        t0 = time.time()
        restarted = False
        while time.time() - t0 < 90 and not restarted:
            restarted = algo.train()["wmrmoe/runner_restarts"] >= 1
        assert restarted, "the hung runner was never restarted"
        before = algo.fragments_from.get(victim, 0)
        for _ in range(10):
            algo.train()
            if algo.fragments_from.get(victim, 0) > before:
                break
        assert algo.fragments_from.get(victim, 0) > before  # the restarted process samples again
    finally:
        algo.stop()


def test_all_env_runners_down_stops_training_with_a_message_not_a_spin(ray_local):
    import time

    import ray

    from wmrmoe_ray.rllib.algorithm import RunnersDownError

    algo = build(runners=1, cpus_per_runner=0.5, overlap_sampling=True, all_runners_down_timeout_s=3.0)
    try:
        algo.train()
        ray.kill(_runner_actor(algo, algo.env_runner_group.healthy_env_runner_ids()[0]), no_restart=True)
        wall, cpu = time.time(), time.process_time()
        with pytest.raises(RunnersDownError, match="env runner\\(s\\) have been down"):
            for _ in range(5):
                algo.train()
        assert time.time() - wall < 60
        assert time.process_time() - cpu < 10  # waited, did not spin
    finally:
        algo.stop()
