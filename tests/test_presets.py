"""Every preset validates and builds; strict loading; the debug preset plans end to end."""

import json

import pytest
import torch

from wmrmoe_ray.bench import planner as bench
from wmrmoe_ray.core.config import PRESETS, MethodConfig, build_parts
from wmrmoe_ray.core.experts import PlannerMemory
from wmrmoe_ray.core.planner import plan
from wmrmoe_ray.core.protocols import LatentActor, LatentDynamics
from wmrmoe_ray.core.router import gate_loss
from wmrmoe_ray.core.strict_config import ConfigError


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_validates_and_builds_all_parts(name):
    cfg = MethodConfig.from_preset(name)
    cfg.validate()
    assert MethodConfig.from_dict(cfg.to_dict()) == cfg
    parts = build_parts(cfg)
    assert isinstance(parts.world_model, LatentDynamics)
    assert isinstance(parts.expert.actor, LatentActor)
    assert parts.router.feat_dim == parts.world_model.feat_dim == cfg.world_model.feat_dim
    assert parts.lagrange.value == cfg.lagrange.init
    assert parts.rule.cfg == cfg.rule


def test_presets_differ_where_they_should():
    debug, cpu, paper = (MethodConfig.from_preset(n) for n in ("debug", "cpu", "paper"))
    assert debug.planner.candidates < cpu.planner.candidates < paper.planner.candidates
    assert paper.planner.horizon == 15 and paper.planner.candidates >= 1000
    assert debug.world_model.deter < cpu.world_model.deter < paper.world_model.deter


# what may differ between the cpu and the paper preset: sizes and the training schedule only
SIZE_KEYS = {
    "world_model": {
        "deter",
        "stoch_groups",
        "stoch_classes",
        "hidden",
        "layers",
        "head_hidden",
        "head_layers",
        "batch_size",
        "seq_len",
    },
    "expert": {"hidden", "critic_hidden", "layers", "critic_layers"},
    "planner": {"candidates", "iterations", "elites"},
    "router": {"hidden"},
    "training": {
        "prefill_steps",
        "planner_start_steps",
        "router_start_steps",
        "imagine_starts",
        "replay_capacity",
    },
}


def test_the_cpu_preset_is_the_paper_preset_at_other_sizes():
    cpu, paper = (MethodConfig.from_preset(n).to_dict() for n in ("cpu", "paper"))
    differ = {(sec, k) for sec in cpu for k in cpu[sec] if cpu[sec][k] != paper[sec][k]}
    assert differ, "the presets are the same"
    assert {(s, k) for s, k in differ if k not in SIZE_KEYS.get(s, set())} == set()
    # the scale the cpu preset must keep (the paper's method: H 15, N >= 512, I >= 2, M 4)
    pc = MethodConfig.from_preset("cpu").planner
    assert pc.horizon == 15 and pc.candidates >= 512 and pc.iterations >= 2 and pc.components == 4
    assert pc.execute == "best_plan" and pc.comfort_weight == 0.0 and pc.speed_value_steps == 0


@pytest.mark.parametrize("components", [2, 1])
def test_debug_preset_plans_end_to_end_with_the_real_parts(components):
    cfg = MethodConfig.from_preset("debug", {"planner": {"components": components, "terminal_value": True}})
    torch.manual_seed(0)
    parts = build_parts(cfg)
    wm = parts.world_model
    B = 3
    obs = torch.from_numpy(bench.scene(B).numpy())
    with torch.no_grad():
        state, _ = wm.obs_step(wm.initial_state(B), torch.zeros(B, 2), obs, torch.ones(B, dtype=torch.bool))

    def critic(feat):
        return parts.expert.critic_r(feat).squeeze(-1), parts.expert.critic_c(feat).squeeze(-1)

    kw = dict(
        actor=parts.expert.actor, rule=parts.rule, router=parts.router, critic=critic, lagrange_lambda=0.3
    )
    memory = PlannerMemory.initial(B, cfg.planner.horizon, 2, components, cfg.planner.init_std)
    traces = []
    for t in range(3):
        res = plan(
            wm, state, obs, cfg.planner, generator=torch.Generator().manual_seed(t), memory=memory, **kw
        )
        assert res.action.shape == (B, 2) and res.action.abs().max() <= 1
        assert bool(torch.isfinite(res.trace.uncertainty).all())
        memory = res.memory
        traces.append(res.trace)
    again = plan(wm, state, obs, cfg.planner, generator=torch.Generator().manual_seed(2), memory=None, **kw)
    assert again.action.shape == (B, 2)
    # the traces feed the router distillation directly
    feat = wm.features(state).detach()
    tr = traces[-1]
    loss, metrics = gate_loss(
        parts.router, feat, tr.g_summary, tr.u_prev, tr.elite_share, tr.uncertainty_per_dim, tr.advantage
    )
    loss.backward()
    assert bool(torch.isfinite(loss)) and "router/loss" in metrics
    assert all(k.startswith("planner/") for k in tr.metrics())


def test_unknown_keys_name_the_nearest_valid_one():
    with pytest.raises(ConfigError, match=r"unknown config key 'planner\.candidate'.*'candidates'"):
        MethodConfig.from_preset("cpu", {"planner": {"candidate": 10}})
    with pytest.raises(ConfigError, match=r"unknown config key 'plannr'.*'planner'"):
        MethodConfig.from_preset("cpu", {"plannr": {}})
    with pytest.raises(ConfigError, match=r"unknown preset 'cpuu'.*'cpu'"):
        MethodConfig.from_preset("cpuu")


@pytest.mark.parametrize(
    "overrides, match",
    [
        ({"planner": {"elites": 4096}}, r"planner\.elites=4096 exceeds planner\.candidates.*lower elites"),
        ({"planner": {"components": 200}}, r"planner\.components=200 is out of range"),
        ({"planner": {"components": 40, "elites": 30}}, "raise elites or lower components"),
        ({"planner": {"min_std": 0.9}}, r"planner\.min_std=0\.9 is out of range"),
        ({"planner": {"gamma_c": 0.0}}, r"planner\.gamma_c=0\.0 is out of range; it must lie in \(0, 1\]"),
        ({"planner": {"execute": "mean"}}, "choose one of 'best_plan', 'top_component'"),
        (
            {"planner": {"use_rl_expert": False, "use_memory_expert": False, "use_rule_expert": False}},
            "enable",
        ),
        ({"planner": {"action_dim": 3}}, "action dims disagree"),
        ({"world_model": {"obs_dim": 12}}, r"set it to 30"),
        ({"router": {"u_temperature": 0}}, r"router\.u_temperature=0\.0 is out of range"),
        ({"training": {"planner_start_steps": 10, "prefill_steps": 100}}, "raise planner_start_steps"),
        ({"training": {"prefill_steps": 4}}, "raise prefill_steps"),
        (
            {"training": {"recent_replay_fraction": 0.9}},
            r"plus training\.recent_replay_fraction=0\.9 exceeds 1",
        ),
        ({"training": {"recent_replay_steps": 0}}, r"training\.recent_replay_steps=0 is out of range"),
        ({"planner": {"candidates": "many"}}, "must be an integer"),
    ],
)
def test_bad_values_raise_errors_that_say_the_fix(overrides, match):
    with pytest.raises(ConfigError, match=match):
        MethodConfig.from_preset("cpu", overrides)


def test_overrides_merge_into_the_preset_and_replace_is_strict():
    cfg = MethodConfig.from_preset("cpu", {"planner": {"candidates": 256}, "lagrange": {"budget": 2.0}})
    base = MethodConfig.from_preset("cpu")
    assert cfg.planner.candidates == 256 and cfg.lagrange.budget == 2.0
    assert cfg.planner.horizon == base.planner.horizon and cfg.world_model == base.world_model
    assert cfg.replace(planner={"plain_cem": True}).planner.plain_cem
    with pytest.raises(ConfigError, match="candidates"):
        cfg.replace(planner={"candidats": 3})


def test_planner_bench_prints_the_documented_record(capsys):
    threads = torch.get_num_threads()
    try:
        assert bench.main(["--preset", "debug", "--json", "--repeats", "2", "--warmup", "0"]) == 0
    finally:
        torch.set_num_threads(threads)
    rec = json.loads(capsys.readouterr().out)
    for key in ("median_ms", "p95_ms", "gflop_per_decision", "achieved_gflops", "matmul_peak_gflops"):
        assert rec[key] > 0, key
    assert rec["batch"] == 1 and rec["threads"] == 1
    assert bench.main(["--preset", "debug", "--method-set", "planner.candidatez=3"]) == 2


def test_training_bench_refuses_bad_arguments_before_starting_ray(capsys):
    from wmrmoe_ray.bench import train as train_bench

    bad = (
        (["--seconds", "0"], "--seconds"),
        (["--mode", "async"], "--mode"),
        (["--preset", "cpuu"], "preset"),
        (["--envs-per-runner", "0"], "--envs-per-runner"),
        (["--rounds", "0"], "--rounds"),
        (["--learner-threads", "0"], "--learner-threads"),
        (["--learner-threads", "1,1"], "--learner-threads"),
        (["--learner-threads", "two"], "--learner-threads"),
        (["--mode", "learner", "--envs-per-runner", "4"], "--envs-per-runner"),
    )
    for argv, match in bad:
        with pytest.raises(SystemExit) as exc:
            train_bench.main(argv)
        assert exc.value.code == 2
        assert match in capsys.readouterr().err
