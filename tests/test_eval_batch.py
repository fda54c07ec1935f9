"""Batched evaluation: episodes of one density stepped in lockstep through one planning call."""

import numpy as np
import pytest

from wmrmoe_ray.core.config import MethodConfig
from wmrmoe_ray.envs.config import CMDPConfig
from wmrmoe_ray.envs.highway_cmdp import HighwayCMDPEnv
from wmrmoe_ray.eval.checkpoint_policy import CheckpointBatchPolicy, CheckpointPolicy
from wmrmoe_ray.eval.episode import run_episode, run_episode_group
from wmrmoe_ray.eval.harness import EpisodeTask, make_groups, make_tasks, run_tasks
from wmrmoe_ray.eval.policies import RulePolicy, resolve

from .conftest import write_debug_checkpoint

ENV = {"vehicles_count": 6, "duration": 2.0}


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return str(write_debug_checkpoint(tmp_path_factory.mktemp("ckpt"), 0.3, ENV))


def env_cfg(density="high"):
    return CMDPConfig.from_dict({**ENV, "density": density})


class Singles:
    """K deterministic single-env policies behind the batch interface (tests the lockstep loop)."""

    def __init__(self, policies):
        self.policies = policies

    def reset(self, *, seeds, infos):
        for p, s, i in zip(self.policies, seeds, infos, strict=False):
            p.reset(seed=s, info=i)

    def act(self, obs, live):
        out = np.full((len(self.policies), 2), np.nan)
        for i in np.flatnonzero(live):
            out[i] = self.policies[i].act(obs[i])
        return out

    def episode_stats(self, index):
        return self.policies[index].episode_stats()


def without_wall(rec):
    return {k: v for k, v in rec.items() if k != "wall_s"}


def test_lockstep_group_gives_the_records_of_single_episodes():
    cfg = env_cfg("high")
    seeds = [11, 12, 13, 14, 15]
    single = [without_wall(run_episode(HighwayCMDPEnv(cfg), RulePolicy(cfg, {}), s)) for s in seeds]
    envs = [HighwayCMDPEnv(cfg) for _ in seeds]
    group = run_episode_group(envs, Singles([RulePolicy(cfg, {}) for _ in seeds]), seeds)
    assert [without_wall(r) for r in group] == single


def test_a_group_of_one_is_the_single_checkpoint_policy(checkpoint):
    cfg = env_cfg("medium")
    a = run_episode(HighwayCMDPEnv(cfg), CheckpointPolicy(checkpoint, cfg, {}), 7)
    (b,) = run_episode_group([HighwayCMDPEnv(cfg)], CheckpointBatchPolicy(checkpoint, cfg, {}), [7])
    assert without_wall(a) == without_wall(b)
    assert sum(a[f"policy_w_{e}"] for e in ("rl", "memory", "rule")) == pytest.approx(1.0, abs=1e-5)
    # each expert's share of the final elites (the router's target): shares of one set of elites
    assert sum(a[f"policy_elite_{e}"] for e in ("rl", "memory", "rule")) == pytest.approx(1.0, abs=1e-5)
    # each expert's proposals: its share of the candidates, their mean R and C, the share within d_H
    assert sum(a[f"policy_budget_{e}"] for e in ("rl", "memory", "rule")) == pytest.approx(1.0, abs=1e-5)
    for e in ("rl", "memory", "rule"):
        assert 0.0 <= a[f"policy_first_feasible_{e}"] <= 1.0 and a[f"policy_first_cost_{e}"] >= 0.0


def test_checkpoint_groups_are_repeatable_and_finished_episodes_leave_the_batch(checkpoint):
    cfg = env_cfg("high").replace(duration=4.0)
    seeds = [1, 2, 3, 4, 5, 6]

    def group():
        envs = [HighwayCMDPEnv(cfg) for _ in seeds]
        return run_episode_group(envs, CheckpointBatchPolicy(checkpoint, cfg, {}), seeds)

    a, b = group(), group()
    assert [without_wall(r) for r in a] == [without_wall(r) for r in b]
    steps = [r["steps"] for r in a]
    assert all(1 <= s <= 40 for s in steps)
    assert [r["seed"] for r in a] == seeds
    for r in a:
        assert 0.0 <= r["policy_feasible_frac"] <= 1.0


def test_groups_share_a_density_and_cover_every_task():
    configs = [env_cfg(d) for d in ("low", "medium", "high")]
    tasks = make_tasks(configs, 10, 0)
    groups = make_groups(tasks, 4)
    assert sorted((t.index, t.env_config["density"]) for g in groups for t in g) == sorted(
        (t.index, t.env_config["density"]) for t in tasks
    )
    for g in groups:
        assert len({t.env_config["density"] for t in g}) == 1 and 1 <= len(g) <= 4
    assert [g[0].env_config["density"] for g in groups[:3]] == ["low", "medium", "high"]
    assert make_groups(tasks, 4) == groups
    with pytest.raises(ValueError, match="at least 1"):
        make_groups(tasks, 0)
    assert all(isinstance(t, EpisodeTask) for g in groups for t in g)


def test_batched_records_do_not_depend_on_the_number_of_workers(checkpoint, ray_local):
    spec = resolve(checkpoint)
    assert spec.batches and not resolve("idm-mobil").batches
    tasks = make_tasks([env_cfg("medium"), env_cfg("high")], 5, 0)
    one = run_tasks(spec, tasks, 1, progress=False, batch=3)
    two = run_tasks(spec, tasks, 2, progress=False, batch=3)
    key = ("density_level", "episode", "seed", "return", "cost", "steps", "success")
    assert [tuple(r[k] for k in key) for r in one] == [tuple(r[k] for k in key) for r in two]
    assert len(one) == 10


def test_planner_settings_of_a_checkpoint_can_be_overridden_strictly(checkpoint):
    from wmrmoe_ray.core.strict_config import ConfigError

    cfg = env_cfg("medium")
    p = CheckpointBatchPolicy(checkpoint, cfg, {"planner": {"horizon": 5, "cost_budget": 0.25}, "seed": 2})
    assert p.cfg.planner.horizon == 5 and p.cfg.planner.cost_budget == 0.25
    base = CheckpointBatchPolicy(checkpoint, cfg, {})
    assert base.cfg.planner.horizon == MethodConfig.from_preset("debug").planner.horizon
    (rec,) = run_episode_group([HighwayCMDPEnv(cfg)], p, [3])
    assert rec["steps"] >= 1
    with pytest.raises(ConfigError, match="horizn"):
        CheckpointBatchPolicy(checkpoint, cfg, {"planner": {"horizn": 5}})
    with pytest.raises(ValueError, match=r"world_model\.deter: an evaluation may change only"):
        CheckpointBatchPolicy(checkpoint, cfg, {"world_model": {"deter": 8}})


def test_an_evaluation_may_read_the_cost_head_without_its_unweighting(checkpoint):
    """``world_model.cost_unweight=false`` reads the trained cost head as trained (up-weighted
    positive costs): the same weights, a predicted cost never below the calibrated one."""
    import torch

    cfg = env_cfg("medium")
    base = CheckpointBatchPolicy(checkpoint, cfg, {})
    raw = CheckpointBatchPolicy(checkpoint, cfg, {"world_model": {"cost_unweight": False}})
    assert base.cfg.world_model.cost_unweight and not raw.cfg.world_model.cost_unweight
    wm_a, wm_b = base.agent.parts.world_model, raw.agent.parts.world_model
    assert all(
        torch.equal(a, b) for a, b in zip(wm_a.state_dict().values(), wm_b.state_dict().values(), strict=True)
    )
    feat = torch.randn(64, wm_a.feat_dim)
    with torch.no_grad():
        calibrated, inflated = wm_a.predict(feat).cost, wm_b.predict(feat).cost
    assert bool((inflated >= calibrated - 1e-6).all()) and bool((inflated > calibrated + 1e-4).any())
    (rec,) = run_episode_group([HighwayCMDPEnv(cfg)], raw, [3])
    assert rec["steps"] >= 1


def test_an_evaluation_may_floor_the_cost_by_the_continuation_head(checkpoint):
    """``world_model.termination_cost=5`` acts on the read-out only: the same weights, a predicted
    cost of at least 5 (1 - cont) and never below the cost head's own."""
    import torch

    cfg = env_cfg("medium")
    base = CheckpointBatchPolicy(checkpoint, cfg, {})
    floored = CheckpointBatchPolicy(checkpoint, cfg, {"world_model": {"termination_cost": 5.0}})
    assert base.cfg.world_model.termination_cost == 0.0
    wm_a, wm_b = base.agent.parts.world_model, floored.agent.parts.world_model
    assert all(
        torch.equal(a, b) for a, b in zip(wm_a.state_dict().values(), wm_b.state_dict().values(), strict=True)
    )
    feat = torch.randn(64, wm_a.feat_dim)
    with torch.no_grad():
        head, low = wm_a.predict(feat), wm_b.predict(feat)
    assert bool((low.cost >= head.cost - 1e-6).all())
    assert bool((low.cost >= 5.0 * (1.0 - low.cont) - 1e-6).all())
    (rec,) = run_episode_group([HighwayCMDPEnv(cfg)], floored, [3])
    assert rec["steps"] >= 1


def test_rule_expert_settings_of_a_checkpoint_can_be_overridden_strictly(checkpoint):
    from wmrmoe_ray.core.strict_config import ConfigError

    cfg = env_cfg("medium")
    p = CheckpointBatchPolicy(checkpoint, cfg, {"rule": {"kp_lateral": 0.5, "kp_heading": 2.0}})
    # the override reaches the rule expert the agent plans and shields with, not only the config
    assert p.agent.parts.rule.cfg.kp_lateral == 0.5 and p.agent.parts.rule.cfg.kp_heading == 2.0
    base = CheckpointBatchPolicy(checkpoint, cfg, {})
    assert base.agent.parts.rule.cfg.kp_heading == MethodConfig.from_preset("debug").rule.kp_heading != 2.0
    (rec,) = run_episode_group([HighwayCMDPEnv(cfg)], p, [3])
    assert rec["steps"] >= 1
    with pytest.raises(ConfigError, match="kp_lateal"):
        CheckpointBatchPolicy(checkpoint, cfg, {"rule": {"kp_lateal": 0.5}})
    with pytest.raises(ConfigError, match=r"rule\.kp_heading"):
        CheckpointBatchPolicy(checkpoint, cfg, {"rule": {"kp_heading": -1.0}})
    with pytest.raises(ValueError, match=r"rule\.<key>"):
        CheckpointBatchPolicy(checkpoint, cfg, {"rule": 3})


def test_eval_cli_names_a_bad_planner_option(checkpoint, tmp_path, capsys):
    from wmrmoe_ray.cli.main import main

    out = tmp_path / "out"
    argv = ["eval", "--policy", checkpoint, "--episodes", "1", "--out", str(out)]
    assert main([*argv, "--policy-option", "planner.cost_budget=-1"]) == 2
    assert "planner.cost_budget" in capsys.readouterr().err
    assert main([*argv, "--batch", "0"]) == 2
    assert "--batch 0" in capsys.readouterr().err
    assert not out.exists()


def test_a_checkpoint_travels_with_its_spec_so_actors_need_no_shared_disk(tmp_path):
    """An eval actor on a node that cannot see the driver's disk builds the policy from the bytes
    its spec carries (``with_payload``), the same policy as from the file."""
    import shutil

    (tmp_path / "run").mkdir()
    src = write_debug_checkpoint(tmp_path / "run", 0.3, ENV)
    spec = resolve(str(src))
    carried = spec.with_payload()
    assert carried.payload and carried == spec  # the bytes do not change what the spec is
    cfg = env_cfg("medium")
    from_disk = without_wall(run_episode(HighwayCMDPEnv(cfg), spec.build(cfg), 7))
    shutil.move(str(src), str(tmp_path / "elsewhere"))  # the path no longer exists here
    with pytest.raises((ValueError, OSError)):
        spec.build(cfg)
    assert without_wall(run_episode(HighwayCMDPEnv(cfg), carried.build(cfg), 7)) == from_disk
    assert carried.batches and carried.build_batch(cfg) is not None
