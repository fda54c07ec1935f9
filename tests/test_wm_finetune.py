"""`wmrmoe wm-finetune`: more world-model updates on a checkpoint's own replay."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import torch

from wmrmoe_ray.core.config import MethodConfig, TrainingConfig
from wmrmoe_ray.offline import wm_check, wm_finetune
from wmrmoe_ray.rllib.manifest import write_manifest
from wmrmoe_ray.rllib.replay import SequenceReplay

from .conftest import write_debug_checkpoint

ENV = {"vehicles_count": 10, "duration": 3.0}


def _replay_state(episodes=6, length=20, seed=0):
    cfg = MethodConfig.from_preset("debug").world_model
    rng = np.random.default_rng(seed)
    replay = SequenceReplay(1000, cfg.obs_dim, cfg.action_dim, seed=seed)
    for _ in range(episodes):
        rows = {
            "obs": rng.uniform(-1, 1, (length, cfg.obs_dim)).astype(np.float32),
            "prev_action": rng.uniform(-1, 1, (length, cfg.action_dim)).astype(np.float32),
            "reward": rng.uniform(0, 1, length).astype(np.float32),
            "cost": np.where(np.arange(length) == length - 1, 5.0, 0.1).astype(np.float32),
            "cont": np.where(np.arange(length) == length - 1, 0.0, 1.0).astype(np.float32),
            "is_first": np.arange(length) == 0,
        }
        replay.add_episode(rows)
    return replay.state_dict()


def _checkpoint(root, replay=True):
    ckpt = root / "checkpoint"
    ckpt.mkdir(parents=True)
    write_debug_checkpoint(ckpt, 0.3, ENV)
    state = {"training_iteration": 1, "wmrmoe": {"replay": _replay_state() if replay else None}}
    with (ckpt / wm_finetune.STATE_FILE).open("wb") as f:
        pickle.dump(state, f)
    write_manifest(ckpt)
    return root


def _changed(a, b):
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    return any(not torch.equal(sa[k], sb[k]) for k in sa)


def test_finetune_writes_models_that_wm_check_loads(tmp_path, one_thread):
    run = _checkpoint(tmp_path / "run")
    out = tmp_path / "ft"
    argv = ["--policy", str(run), "--out", str(out), "--updates", "6", "--save-at", "3,6", "--no-progress"]
    assert wm_finetune.main(argv) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["updates"] == 6 and res["saved"] == ["wm-3.pt", "wm-6.pt"] and res["replay_rows"] == 120
    assert res["replay_cost_rows"] == 6  # one terminal cost of 5 per episode
    _, before = wm_check._load_model(str(run))
    cfg, after = wm_check._load_model(str(out / "wm-6.pt"))
    assert cfg == before.cfg  # no --set: the checkpoint's own config
    assert _changed(before, after)  # the updates changed the checkpoint's weights ...
    _, mid = wm_check._load_model(str(out / "wm-3.pt"))
    assert _changed(mid, after)  # ... and the last three updates changed them again
    # the same command again is refused without --overwrite, and the results stay
    assert wm_finetune.main(argv) == 2
    assert json.loads((out / "results.json").read_text()) == res


def test_finetune_settings_and_fresh(tmp_path, one_thread):
    run = _checkpoint(tmp_path / "run")
    out = tmp_path / "cw"
    base = ["--policy", str(run), "--updates", "2", "--no-progress"]
    assert wm_finetune.main([*base, "--out", str(out), "--set", "cost_weight=10"]) == 0
    cfg, _ = wm_check._load_model(str(out / "wm-2.pt"))
    assert cfg.cost_weight == 10.0
    fresh = tmp_path / "fresh"
    assert wm_finetune.main([*base, "--out", str(fresh), "--fresh", "--set", "deter=8"]) == 0
    cfg, wm = wm_check._load_model(str(fresh / "wm-2.pt"))
    assert cfg.deter == 8 and wm.h0.shape == (8,)


@pytest.mark.parametrize(
    "extra, words",
    [
        (["--set", "deter=8"], "--fresh"),
        (["--set", "cost_wieght=3"], "cost_weight"),
        (["--set", "cost_weight=-1"], "cost_weight"),
        (["--updates", "0"], "--updates"),
        (["--save-at", "9"], "--save-at"),
    ],
)
def test_finetune_rejects_bad_arguments(tmp_path, extra, words, capsys):
    run = _checkpoint(tmp_path / "run")
    out = tmp_path / "ft"
    assert wm_finetune.main(["--policy", str(run), "--out", str(out), "--updates", "4", *extra]) == 2
    assert words in capsys.readouterr().err and not out.exists()


def test_finetune_rejects_checkpoints_without_a_usable_replay(tmp_path, capsys):
    def refused(policy, words):
        out = tmp_path / "ft"
        assert wm_finetune.main(["--policy", str(policy), "--out", str(out), "--no-progress"]) == 2
        assert words in capsys.readouterr().err and not out.exists()

    snapshot = tmp_path / "snap"
    snapshot.mkdir()
    write_debug_checkpoint(snapshot, 0.3, ENV)  # a snapshot: the policy file only
    refused(snapshot, "snapshot")
    refused(_checkpoint(tmp_path / "noreplay", replay=False), "--no-save-replay")
    tampered = _checkpoint(tmp_path / "tampered")
    with (tampered / "checkpoint" / wm_finetune.STATE_FILE).open("ab") as f:
        f.write(b"x")
    refused(tampered, "manifest")
    refused(tmp_path / "missing", "no wmrmoe_policy.pt")


def test_planner_training_ratio_counts_updates_after_the_planner_starts():
    same = TrainingConfig(training_ratio=64.0, planner_start_steps=1000)
    assert same.target_updates(5000, 1024) == int(64 * 5000 / 1024)  # unset: one ratio throughout
    late = TrainingConfig(training_ratio=64.0, planner_start_steps=1000, planner_training_ratio=256.0)
    assert late.target_updates(1000, 1024) == same.target_updates(1000, 1024)  # up to the start: unchanged
    assert late.target_updates(5000, 1024) == int((64 * 1000 + 256 * 4000) / 1024)
    with pytest.raises(Exception, match="planner_training_ratio"):
        MethodConfig.from_preset("cpu", {"training": {"planner_training_ratio": -1}})
    for preset in ("cpu", "paper", "debug"):
        assert MethodConfig.from_preset(preset).training.planner_training_ratio == 0.0
