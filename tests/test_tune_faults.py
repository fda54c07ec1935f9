"""Tune trial faults: a trial that raises is retried from its checkpoint; one that fails on every
try is reported while the sweep aggregates the others (fault injection: tune/trial.py)."""

import json
import os
import pathlib
import subprocess
import sys

import pyarrow.parquet as pq
import pytest

from wmrmoe_ray.tune.trial import FAIL_SEED_ENV, RAISE_ONCE_ENV

pytestmark = pytest.mark.ray

REPO = pathlib.Path(__file__).resolve().parents[1]


def test_a_raising_trial_resumes_from_its_checkpoint_and_a_failing_one_is_reported(tmp_path):
    out = tmp_path / "sweep"
    marker = tmp_path / "fault"
    marker.mkdir()
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", RAISE_ONCE_ENV: str(marker), FAIL_SEED_ENV: "1"}
    env.pop("RAY_ADDRESS", None)
    cmd = [sys.executable, "-m", "wmrmoe_ray.cli", "tune", "tune_configs/seeds.yaml", "--smoke"]
    cmd += ["--out", str(out), "--no-progress", "--workers", "1", "--spec-set", "max_concurrent_trials=1"]
    cmd += ["--spec-set", "budget.stop_env_steps=200", "--spec-set", "budget.checkpoint_every=2"]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=900)
    text = proc.stdout + proc.stderr
    assert proc.returncode == 1, text[-4000:]  # one trial failed for good
    assert (marker / "raised").read_text().strip() == "seed 0"  # the retried fault fired
    meta = json.loads((out / "sweep.json").read_text())
    by_seed = {int(t["cell"]["training.seed"]): t for t in meta["trials"]}
    assert by_seed[1]["failed"] and "InjectedTrialFault" in by_seed[1]["error"]
    assert meta["failed_trials"] == [by_seed[1]["trial_id"]]
    assert not by_seed[0].get("failed") and by_seed[0]["metrics"]["env_steps"] >= 200
    assert "Failed trials" in (out / "summary.md").read_text()
    # seed 0 went on from its checkpoint after the fault, not from zero
    rows = [json.loads(x) for x in (out / "tune" / "seeds" / by_seed[0]["trial_id"] / "result.json").open()]
    restored = [r for r in rows if r.get("restored_env_steps", 0) > 0]
    assert restored, [r.get("env_steps") for r in rows]
    assert restored[0]["env_steps"] > restored[0]["restored_env_steps"] >= 40
    # the other cell still aggregates: its evaluation is in the tables
    assert len(pq.read_table(out / "results.parquet")) >= 1
    episodes = pq.read_table(out / "episodes.parquet").to_pydict()
    assert episodes["train_seed"] and set(episodes["train_seed"]) == {0}
