"""The rule safety layer (core/safety.py): apart from the method, opt-in, acting only where its
triggers say; configs saved before it left the planner are migrated."""

import pytest
import torch

import wmrmoe_ray.core.agent as agent_module
from wmrmoe_ray.core.agent import Agent
from wmrmoe_ray.core.config import PRESETS, MethodConfig, build_parts
from wmrmoe_ray.core.layout import DEFAULT_LAYOUT
from wmrmoe_ray.core.rule_expert import RuleExpert
from wmrmoe_ray.core.safety import RuleSafetyLayer, SafetyLayerConfig, migrate_saved
from wmrmoe_ray.core.strict_config import ConfigError

from .conftest import make_obs

# every rule of the layer off; each test switches on the one it checks
_OFF = dict(
    layer="rule",
    budget=0.0,
    brake=0.0,
    dwell=0,
    release_brake=0.0,
    release_switch=0.0,
    action_smoothing=(0.0, 0.0),
    accel_envelope=0.0,
)


def _layer(cost_budget=1.0, **kw):
    cfg = SafetyLayerConfig(**{**_OFF, **kw})
    return RuleSafetyLayer(cfg, cost_budget, rule=RuleExpert())


def _obs(*neighbours, ego_y=4.0):
    return torch.from_numpy(make_obs(DEFAULT_LAYOUT, ego_y=ego_y, neighbours=list(neighbours))).float()[None]


CLOSE, MILD, FREE = (12.0, 0.0, -10.0), (50.0, 0.0, -1.0), None  # a close slow leader, a far one, none


def _o(which):
    return _obs() if which is None else _obs(which)


def test_every_preset_has_the_safety_layer_off():
    for name in PRESETS:
        cfg = MethodConfig.from_preset(name)
        assert cfg.safety.layer == "off" and not cfg.safety.on, name
        assert "safety" not in PRESETS[name], name


def test_the_shield_replaces_the_plan_only_when_the_plans_cost_is_above_the_budget():
    rule = RuleExpert()
    obs = torch.cat([_obs(ego_y=0.0), _obs(ego_y=4.0)])
    plan_action = torch.tensor([[0.9, 0.1], [0.9, 0.1]])
    safe = rule(obs).float().clamp(-1, 1)
    for budget, cost_budget in [(0.0, 0.5), (0.5, 100.0)]:  # budget 0: the planner's d_H
        out = _layer(cost_budget, budget=budget)(plan_action, torch.tensor([1.0, 0.2]), None, obs)
        assert out.shielded.tolist() == [True, False]
        assert torch.allclose(out.action[0], safe[0]) and torch.equal(out.action[1], plan_action[1])


def test_the_hold_moves_the_plans_action_part_way_and_leaves_the_shields_unless_asked():
    obs = torch.cat([_obs(), _obs()])
    prev = torch.tensor([[0.9, 0.4], [-0.2, 0.0]])
    plan_action = torch.tensor([[0.3, -0.5], [0.3, -0.5]])
    feasible = torch.zeros(2)
    held = _layer(action_smoothing=(0.6, 0.6))(plan_action, feasible, prev, obs)
    assert torch.allclose(held.action, prev + 0.4 * (plan_action - prev), atol=1e-6)
    steer = _layer(action_smoothing=(0.0, 0.8))(plan_action, feasible, prev, obs)
    assert torch.equal(steer.action[:, 0], plan_action[:, 0])
    assert torch.allclose(steer.action[:, 1], prev[:, 1] + 0.2 * (plan_action[:, 1] - prev[:, 1]), atol=1e-6)
    safe = RuleExpert()(obs).float().clamp(-1, 1)
    costly = torch.full((2,), 5.0)
    shield = _layer(action_smoothing=(0.6, 0.6))(plan_action, costly, prev, obs)
    assert bool(shield.shielded.all()) and torch.allclose(shield.action, safe)
    both = _layer(action_smoothing=(0.6, 0.6), hold_shield=True)(plan_action, costly, prev, obs)
    assert torch.allclose(both.action, prev + 0.4 * (safe - prev), atol=1e-6)
    steer = _layer(action_smoothing=(0.6, 0.6), hold_shield_steer=True)(plan_action, costly, prev, obs)
    assert torch.allclose(steer.action[:, 0], safe[:, 0])
    assert torch.allclose(steer.action[:, 1], prev[:, 1] + 0.4 * (safe[:, 1] - prev[:, 1]), atol=1e-6)


def test_the_brake_trigger_lets_idm_mobil_act_when_it_brakes_hard():
    obs = torch.cat([_o(CLOSE), _o(FREE)])
    brake = RuleExpert()(obs).float().clamp(-1, 1)
    assert float(brake[0, 0]) < -0.6 < float(brake[1, 0])
    plan_action, feasible = torch.tensor([[0.8, 0.0], [0.8, 0.0]]), torch.zeros(2)
    out = _layer(brake=0.6)(plan_action, feasible, None, obs)
    assert out.shielded.tolist() == [True, False] and torch.allclose(out.action[0], brake[0])
    assert torch.equal(out.action[1], plan_action[1])
    assert not bool(_layer()(plan_action, feasible, None, obs).shielded.any())


def _steps(layer, sequence, plan_action=(0.9, 0.0)):
    """The layer along (1, D) observations with the dwell carried; shielded per step. The plan
    accelerates hard and is always feasible: only the brake trigger and the dwell shield."""
    left, out = None, []
    a = torch.tensor([plan_action])
    for which in sequence:
        o = _o(which)
        res = layer(a, torch.zeros(1), None, o, left)
        left = res.left
        out.append(bool(res.shielded[0]))
        expected = layer.rule(o).float().clamp(-1, 1)[0] if out[-1] else a[0]
        assert torch.allclose(res.action[0], expected)
    return out


def test_the_dwell_keeps_the_shield_on_for_n_steps_after_its_last_trigger():
    layer = _layer(brake=0.6, dwell=2)
    assert _steps(layer, [CLOSE, FREE, FREE, FREE]) == [True, True, True, False]
    assert _steps(_layer(brake=0.6), [CLOSE, FREE, FREE]) == [True, False, False]  # no dwell
    # a new trigger restarts the count; a dwell passed in without a dwell setting is ignored
    again = layer(torch.tensor([[0.9, 0.0]]), torch.zeros(1), None, _o(CLOSE), torch.tensor([1]))
    assert again.left.tolist() == [2]
    plain = _layer(brake=0.6)(torch.tensor([[0.9, 0.0]]), torch.zeros(1), None, _o(FREE), torch.tensor([5]))
    assert not bool(plain.shielded.any()) and plain.left.tolist() == [0]


def test_the_release_brake_keeps_the_shield_on_while_idm_mobil_still_brakes():
    rule = RuleExpert()
    assert -0.6 < float(rule(_o(MILD))[0, 0]) < -0.2 < 0.0 < float(rule(_o(FREE))[0, 0])
    sequence = [CLOSE] + [MILD] * 4 + [FREE] * 3
    held = _steps(_layer(brake=0.6, dwell=2, release_brake=0.2), sequence)
    assert held == [True] * 5 + [True, True, False]
    assert _steps(_layer(brake=0.6, dwell=2), sequence) == [True, True, True] + [False] * 5
    assert _steps(_layer(brake=0.6, release_brake=0.2), sequence) == [True] + [False] * 7
    assert _steps(_layer(brake=0.6, dwell=2, release_brake=0.2), [MILD] * 3) == [False] * 3


def test_the_release_switch_hands_back_only_where_the_switch_is_cheap():
    sequence = [CLOSE] + [FREE] * 5
    for threshold, expected in [(0.05, [True] * 6), (10.0, [True, True, True, False, False, False])]:
        out = _steps(_layer(brake=0.6, dwell=2, release_switch=threshold), sequence)
        assert out == expected, (threshold, out)


def test_the_envelope_caps_the_plans_acceleration_at_idm_mobils_plus_the_margin():
    obs = torch.cat([_o(MILD), _o(FREE)])
    safe = RuleExpert()(obs).float().clamp(-1, 1)
    fast = torch.tensor([[0.95, 0.2], [0.95, -0.2]])
    out = _layer(accel_envelope=0.3)(fast, torch.zeros(2), None, obs)
    assert not bool(out.shielded.any())
    assert torch.allclose(out.action[:, 0], safe[:, 0] + 0.3) and torch.equal(out.action[:, 1], fast[:, 1])
    slow = torch.tensor([[-0.9, 0.0], [-0.9, 0.0]])
    assert torch.equal(_layer(accel_envelope=0.3)(slow, torch.zeros(2), None, obs).action, slow)


def test_the_layer_acts_only_where_its_triggers_say():
    # the tuned defaults (every rule on): wherever no trigger fires and no dwell is carried, the
    # executed action is the plan's, held (the envelope does not bind for a braking plan)
    layer = RuleSafetyLayer(SafetyLayerConfig(layer="rule"), 1.5, rule=RuleExpert())
    obs = torch.cat([_o(FREE), _o(FREE), _o(CLOSE), _o(FREE)])
    plan_action = torch.tensor([[-0.5, 0.1], [-0.5, 0.1], [-0.5, 0.1], [-0.5, 0.1]])
    cost = torch.tensor([0.1, 0.9, 0.1, 0.1])  # row 1: above the layer's budget 0.4; row 2: brakes
    prev = torch.zeros(4, 2)
    out = layer(plan_action, cost, prev, obs, torch.tensor([0, 0, 0, 3]))  # row 3: dwell carried
    assert out.shielded.tolist() == [False, True, True, True]
    assert torch.allclose(out.action[0], 0.5 * plan_action[0])  # the hold (0.5, 0.5) only


def test_the_agent_executes_the_plans_first_action_without_the_layer(monkeypatch):
    calls = {"plan": [], "layer": 0}
    real_plan = agent_module.plan

    def spy_plan(*a, **kw):
        res = real_plan(*a, **kw)
        calls["plan"].append(res.action.clone())
        return res

    real_layer_call = RuleSafetyLayer.__call__

    def spy_layer(self, *a, **kw):
        calls["layer"] += 1
        return real_layer_call(self, *a, **kw)

    monkeypatch.setattr(agent_module, "plan", spy_plan)
    monkeypatch.setattr(RuleSafetyLayer, "__call__", spy_layer)
    for layer in ("off", "rule"):
        cfg = MethodConfig.from_preset("debug", {"safety": {"layer": layer, "brake": 0.01}})
        agent = Agent(build_parts(cfg), cfg)
        obs = torch.cat([_o(CLOSE), _o(FREE)])
        state, gen = agent.initial_state(2), torch.Generator().manual_seed(0)
        first = torch.ones(2, dtype=torch.bool)
        for _ in range(3):
            action, state, trace = agent.step(state, obs, first, lagrange_lambda=0.0, generator=gen)
            first = torch.zeros(2, dtype=torch.bool)
            if layer == "off":
                assert torch.equal(action, calls["plan"][-1].clamp(-1, 1))
                assert trace["shielded"].tolist() == [0.0, 0.0]
        if layer == "off":
            assert calls["layer"] == 0
        else:  # row 0's IDM-MOBIL brakes hard behind the close leader: the shield takes over
            assert calls["layer"] == 3 and trace["shielded"].tolist()[0] == 1.0


def test_the_agent_carries_the_dwell_across_steps_and_resets_it_with_the_episode():
    over = {
        "safety": {
            "layer": "rule",
            "budget": 100.0,
            "brake": 0.6,
            "dwell": 3,
            "release_brake": 0.0,
            "release_switch": 0.0,
        }
    }
    cfg = MethodConfig.from_preset("debug", over)
    agent = Agent(build_parts(cfg), cfg)
    gen = torch.Generator().manual_seed(0)
    state = agent.initial_state(2)
    step = torch.cat([_o(CLOSE), _o(FREE)])
    free = torch.cat([_o(FREE), _o(FREE)])
    first = torch.ones(2, dtype=torch.bool)
    _, state, trace = agent.step(state, step, first, lagrange_lambda=0.0, generator=gen)
    assert trace["shielded"].tolist() == [1.0, 0.0] and state["shield_left"].tolist() == [3.0, 0.0]
    no = torch.zeros(2, dtype=torch.bool)
    for left in (2.0, 1.0, 0.0):
        _, state, trace = agent.step(state, free, no, lagrange_lambda=0.0, generator=gen)
        assert trace["shielded"].tolist() == [1.0, 0.0] and state["shield_left"].tolist() == [left, 0.0]
    _, state, trace = agent.step(state, free, no, lagrange_lambda=0.0, generator=gen)
    assert trace["shielded"].tolist() == [0.0, 0.0]
    state["shield_left"] = torch.tensor([2.0, 2.0])  # a new episode in env 0 drops its dwell
    _, state, trace = agent.step(state, free, torch.tensor([True, False]), lagrange_lambda=0.0, generator=gen)
    assert trace["shielded"].tolist() == [0.0, 1.0]


def test_the_layer_and_the_rule_ablation_contradict():
    with pytest.raises(ConfigError, match="contradict"):
        MethodConfig.from_preset(
            "debug", {"safety": {"layer": "rule"}, "planner": {"use_rule_expert": False}}
        )


@pytest.mark.parametrize(
    "bad, match",
    [
        (dict(layer="shield"), "safety.layer"),
        (dict(budget=-1.0), "safety.budget"),
        (dict(brake=1.5), "safety.brake"),
        (dict(dwell=-1), "safety.dwell"),
        (dict(release_brake=1.5), "safety.release_brake"),
        (dict(release_switch=-0.1), "safety.release_switch"),
        (dict(accel_envelope=-0.1), "safety.accel_envelope"),
        (dict(action_smoothing=(0.5, 1.0)), "safety.action_smoothing"),
        (dict(action_smoothing=(0.5,)), "safety.action_smoothing"),
        (dict(switch_weights=(0.2,)), "safety.switch_weights"),
    ],
)
def test_settings_are_validated(bad, match):
    with pytest.raises(ConfigError, match=match):
        SafetyLayerConfig(**bad).validate()


@pytest.mark.parametrize("key", ["infeasible_action", "shield_dwell", "accel_envelope", "action_smoothing"])
def test_the_planners_old_shield_keys_name_their_new_place(key):
    value = {"infeasible_action": "rule", "action_smoothing": [0.5, 0.5]}.get(key, 1)
    with pytest.raises(ConfigError, match="safety"):
        MethodConfig.from_preset("debug", {"planner": {key: value}})


def _old_saved(kind):
    cfg = MethodConfig.from_preset("cpu").to_dict()
    old = {
        "infeasible_action": kind,
        "shield_budget": 0.4,
        "shield_brake": 0.6,
        "shield_dwell": 5,
        "shield_release_brake": 0.3,
        "shield_release_switch": 0.2,
        "shield_hold": False,
        "shield_hold_steer": False,
        "action_smoothing": [0.5, 0.5],
        "accel_envelope": 0.4 if kind == "rule" else 0.0,
    }
    cfg.pop("safety")
    cfg["planner"] = {**cfg["planner"], **old}
    cfg["rule"] = {**cfg["rule"], "recentre_kp_heading": 2.5, "heading_lookahead": 1.0}
    return cfg


def test_configs_saved_with_the_shield_in_the_planner_are_migrated():
    shielded = MethodConfig.from_saved(_old_saved("rule"))
    assert (
        shielded.safety.layer == "rule"
        and shielded.safety.dwell == 5
        and shielded.safety.accel_envelope == 0.4
    )
    assert shielded.safety.rule_heading_lookahead == 1.0 and shielded.rule.heading_lookahead == 1.0
    plain = MethodConfig.from_saved(_old_saved("lowest_cost"))
    assert plain.safety == SafetyLayerConfig()  # off, its inert settings dropped
    today = MethodConfig.from_preset("cpu").to_dict()
    assert migrate_saved(today) is today  # nothing to migrate
