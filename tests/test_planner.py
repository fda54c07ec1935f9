"""GMM-CCEM against a fake, analytic world model (Acme's MPPI test; STYLE: planner properties)."""

import dataclasses
import math

import pytest
import torch

from wmrmoe_ray.core.experts import (
    MEMORY,
    RL,
    RULE,
    PlannerMemory,
    correlate_in_time,
    gmm_slot_actions,
    memory_gmm,
)
from wmrmoe_ray.core.gmm import GMM
from wmrmoe_ray.core.layout import DEFAULT_LAYOUT
from wmrmoe_ray.core.planner import PlannerConfig, plan
from wmrmoe_ray.core.protocols import LatentActor, LatentDynamics, Prediction
from wmrmoe_ray.core.router import Router
from wmrmoe_ray.core.rule_expert import RuleExpert

from .conftest import make_obs


class PointDynamics:
    """``p_{k+1} = p_k + gain * a_k`` in 2-D; features ``[p, a_last]``; analytic reward, cost, cont.

    With ``noise > 0`` the step adds Gaussian noise drawn from the ``generator`` it is given
    (a stochastic world model that honours the planner's generator).
    """

    def __init__(self, reward_fn, cost_fn=None, cont_fn=None, gain=1.0, noise=0.0, decoded=None):
        self.reward_fn, self.cost_fn, self.cont_fn = reward_fn, cost_fn, cont_fn
        self.gain, self.noise = gain, noise
        self.decoded = torch.zeros(DEFAULT_LAYOUT.obs_dim) if decoded is None else decoded
        self.decode_calls = 0

    @property
    def feat_dim(self):
        return 4

    def initial(self, batch):
        return {"p": torch.zeros(batch, 2), "a": torch.zeros(batch, 2)}

    def img_step(self, state, action, generator=None):
        p = state["p"] + self.gain * action
        if self.noise > 0:
            p = p + self.noise * torch.randn(p.shape, generator=generator)
        return {"p": p, "a": action}

    def features(self, state):
        return torch.cat([state["p"], state["a"]], -1)

    def predict(self, feat):
        p, a = feat[..., :2], feat[..., 2:]
        zeros = torch.zeros_like(p[..., 0])
        cost = zeros if self.cost_fn is None else self.cost_fn(p, a)
        cont = torch.ones_like(zeros) if self.cont_fn is None else self.cont_fn(p, a)
        return Prediction(self.reward_fn(p, a), cost, cont)

    def decode(self, feat):
        self.decode_calls += 1
        return self.decoded.expand(*feat.shape[:-1], -1)


class FixedActor:
    """A deterministic 'policy': always the same action (the generator is accepted and unused)."""

    def __init__(self, action):
        self.action = torch.tensor(action)

    def sample(self, feat, generator=None):
        return self.action.expand(*feat.shape[:-1], -1)


def _target(a_star):
    a_star = torch.tensor(a_star)
    return lambda p, a: -((a - a_star) ** 2).sum(-1)


def _cfg(**kw):
    base = dict(
        horizon=5,
        candidates=256,
        elites=32,
        iterations=4,
        components=2,
        use_rl_expert=False,
        use_rule_expert=False,
        uniform_router=True,
    )
    base.update(kw)
    cfg = PlannerConfig(**base)
    cfg.validate()
    return cfg


def _plan(dyn, cfg, seed=0, batch=1, **kw):
    obs = kw.pop("obs", torch.zeros(batch, DEFAULT_LAYOUT.obs_dim))
    return plan(dyn, dyn.initial(batch), obs, cfg, generator=torch.Generator().manual_seed(seed), **kw)


def test_fakes_implement_the_protocols():
    assert isinstance(PointDynamics(_target([0, 0])), LatentDynamics)
    assert isinstance(FixedActor([0.0, 0.0]), LatentActor)


@pytest.mark.parametrize("plain_cem", [False, True])
def test_known_optimum_found(plain_cem):
    # r_k = -|a_k - a*|^2: the optimum is a* at every step
    a_star = [0.3, -0.5]
    res = _plan(PointDynamics(_target(a_star)), _cfg(plain_cem=plain_cem, iterations=8), batch=2)
    assert torch.allclose(res.action, torch.tensor([a_star, a_star]), atol=0.03), res.action
    assert torch.allclose(res.trace.plan, torch.tensor(a_star).expand(2, 5, 2), atol=0.05)
    assert float(res.trace.plan_return.min()) > -0.01  # the optimum's return is 0


def test_actions_within_bounds_when_the_optimum_lies_outside():
    res = _plan(PointDynamics(_target([2.5, -3.0])), _cfg(iterations=8), batch=3)
    for t in (res.action, res.trace.plan, res.trace.candidate_first_actions, res.trace.elite_first_actions):
        assert t.abs().max() <= 1.0
    assert bool((res.action[:, 0] > 0.85).all() and (res.action[:, 1] < -0.85).all()), res.action


def test_inputs_are_not_modified():
    dyn = PointDynamics(_target([0.2, 0.1]), cost_fn=lambda p, a: p.abs().sum(-1), noise=0.05)
    cfg = _cfg(use_rl_expert=True, use_rule_expert=True, uniform_router=False)
    state = {"p": torch.randn(2, 2), "a": torch.randn(2, 2)}
    obs = torch.stack([torch.from_numpy(make_obs(DEFAULT_LAYOUT, ego_y=4.0)) for _ in range(2)])
    parts = dict(actor=FixedActor([0.1, 0.0]), rule=RuleExpert(), router=Router(4))
    first = plan(dyn, state, obs, cfg, generator=torch.Generator().manual_seed(0), **parts)
    memory = first.memory
    copies = (
        {k: v.clone() for k, v in state.items()},
        obs.clone(),
        {k: v.clone() for k, v in memory.as_dict().items()},
    )
    plan(
        dyn,
        state,
        obs,
        cfg,
        generator=torch.Generator().manual_seed(1),
        memory=memory,
        lagrange_lambda=0.5,
        **parts,
    )
    assert all(torch.equal(state[k], copies[0][k]) for k in state)
    assert torch.equal(obs, copies[1])
    assert all(torch.equal(v, copies[2][k]) for k, v in memory.as_dict().items())


def test_same_seed_same_plan_other_seed_other_plan():
    # stochastic dynamics that draw from the planner's generator
    dyn = PointDynamics(_target([0.2, 0.1]), cost_fn=lambda p, a: p.abs().sum(-1), noise=0.05)
    cfg = _cfg(cost_budget=1.0)
    a, b, c = (_plan(dyn, cfg, seed=s, batch=2) for s in (5, 5, 6))
    for x, y in zip(a.trace, b.trace, strict=True):
        assert torch.equal(x, y)
    assert torch.equal(a.action, b.action)
    assert not torch.equal(a.action, c.action)


def test_no_feasible_candidate_takes_the_lowest_cost_fallback_and_traces_it():
    # reward wants a[0] = +1, but every step costs 1 + a[0]^2 > d_H: nothing is feasible, so the
    # elites are the lowest-cost candidates (SafeDreamer), which pull a[0] to 0
    dyn = PointDynamics(lambda p, a: a[..., 0], cost_fn=lambda p, a: 1.0 + a[..., 0] ** 2)
    res = _plan(dyn, _cfg(cost_budget=0.5), batch=2)
    tr = res.trace
    assert bool(tr.fallback.all()) and int(tr.feasible_count.max()) == 0
    assert bool((tr.fallback_iterations == 4).all())
    assert not bool(tr.plan_feasible.any())
    assert res.action[:, 0].abs().max() < 0.15, res.action
    # the same problem with a budget everything meets: the return wins, no fallback
    loose = _plan(dyn, _cfg(cost_budget=100.0), batch=2)
    assert not bool(loose.trace.fallback.any()) and bool((loose.trace.feasible_count == 256).all())
    assert bool((loose.action[:, 0] > 0.7).all()), loose.action


def test_comfort_term_is_the_known_action_change_penalty_and_smooths_the_plan():
    # zero model reward: R is exactly -w * sum_k gamma^k (w_a |da_k| + w_s |ds_k|), a_{-1} = prev
    dyn = PointDynamics(lambda p, a: torch.zeros_like(a[..., 0]))
    cfg = _cfg(comfort_weight=2.0, gamma=0.9, iterations=1)
    prev = torch.tensor([[0.5, -0.2], [0.0, 0.0]])
    res = _plan(dyn, cfg, batch=2, prev_action=prev)
    seq = res.trace.plan  # (B, H, A)
    steps = torch.cat([prev[:, None], seq], 1).diff(dim=1).abs()  # (B, H, A)
    disc = 0.9 ** torch.arange(5.0)
    expected = -2.0 * ((steps[..., 0] * 0.2 + steps[..., 1] * 1.0) * disc).sum(-1)
    assert torch.allclose(res.trace.plan_return, expected, atol=1e-5)
    # with reward pulling toward a* and the comfort term on, the first action moves toward prev
    a_star, prev = [0.3, -0.5], torch.tensor([[0.3, 0.5]])
    far = _plan(PointDynamics(_target(a_star)), _cfg(iterations=8), prev_action=prev)
    near = _plan(PointDynamics(_target(a_star)), _cfg(iterations=8, comfort_weight=1.0), prev_action=prev)
    assert float((near.action - prev).abs().sum()) < float((far.action - prev).abs().sum()) - 0.1


class SpeedDynamics(PointDynamics):
    """PointDynamics whose decoded ego speed is ``20 + 20 * clamp(p_x, -1, 1)`` m/s (norm = p_x)."""

    def decode(self, feat):
        out = torch.zeros(*feat.shape[:-1], DEFAULT_LAYOUT.obs_dim)
        out[..., 2] = feat[..., 0].clamp(-1.0, 1.0)  # ego vx, normalised by (v - 20) / 20
        return out


def _speed_obs(v):
    return torch.from_numpy(make_obs(DEFAULT_LAYOUT, ego_v=v)).float()


@pytest.mark.parametrize("v, r_effi", [(30.0, 1.0), (35.0, 1.0), (20.0, 0.0), (10.0, -1.0), (15.0, -0.5)])
def test_speed_value_is_the_known_efficiency_of_the_decoded_final_speed(v, r_effi):
    # zero model reward, a constant decoded speed: R = gamma^H sum_{j<K} gamma^j r_effi(v), r_effi
    # the env's efficiency reward on reward.speed_range = [10, 30]
    dyn = PointDynamics(lambda p, a: torch.zeros_like(a[..., 0]), decoded=_speed_obs(v))
    res = _plan(dyn, _cfg(gamma=0.9, iterations=1, speed_value_steps=4))
    expected = 0.9**5 * r_effi * sum(0.9**j for j in range(4))
    assert torch.allclose(res.trace.plan_return, torch.tensor([expected]), atol=1e-5)
    # it fades linearly with the plan's predicted cost: C = 5 * 0.04 = 0.2 of speed_value_cost 0.4
    costly = PointDynamics(
        lambda p, a: torch.zeros_like(a[..., 0]),
        cost_fn=lambda p, a: torch.full_like(a[..., 0], 0.04),
        decoded=_speed_obs(v),
    )
    faded = _plan(costly, _cfg(gamma=0.9, iterations=1, speed_value_steps=4, speed_value_cost=0.4))
    assert torch.allclose(faded.trace.plan_return, torch.tensor([0.5 * expected]), atol=1e-5)
    off = _plan(dyn, _cfg(gamma=0.9, iterations=1))
    assert torch.allclose(off.trace.plan_return, torch.zeros(1)) and dyn.decode_calls == 2


def test_speed_value_makes_a_reward_blind_planner_accelerate():
    # the model's reward says nothing about speed; the decoded speed grows with sum_k a_k[0]
    dyn = SpeedDynamics(lambda p, a: torch.zeros_like(a[..., 0]), gain=0.1)
    on = _plan(dyn, _cfg(speed_value_steps=10), batch=4)
    assert bool((on.trace.plan[..., 0].mean(-1) > 0.5).all()), on.trace.plan[..., 0]
    off = _plan(dyn, _cfg(), batch=4)
    assert float(off.trace.plan[..., 0].mean()) < 0.3


@pytest.mark.parametrize(
    "bad, match",
    [
        (dict(comfort_weight=-1.0), "comfort_weight"),
        (dict(comfort_action_weights=(0.2,)), "comfort_action_weights"),
        (dict(speed_value_steps=-1), "speed_value_steps"),
        (dict(speed_value_cost=-0.1), "speed_value_cost"),
        (dict(speed_value_range=(30.0, 10.0)), "speed_value_range"),
        (dict(mean_momentum=1.0), "mean_momentum"),
        (dict(mean_momentum=-0.1), "mean_momentum"),
        (dict(noise_correlation=1.0), "noise_correlation"),
        (dict(noise_correlation=-0.1), "noise_correlation"),
        (dict(rescore_samples=-1), "rescore_samples"),
        (dict(rescore_samples=4, rescore_cost="median"), "rescore_cost"),
        (dict(rescore_samples=4, plain_cem=True), "rescore_samples"),
        (dict(rescore_samples=4, imagine_sample=False), "imagine_sample"),
        (dict(rescore_samples=4, execute="top_component"), "best_plan"),
    ],
)
def test_return_term_settings_are_validated(bad, match):
    from wmrmoe_ray.core.strict_config import ConfigError

    with pytest.raises(ConfigError, match=match):
        PlannerConfig(**bad).validate()


def test_partly_feasible_elites_are_feasible():
    # cost only when a[1] > 0; the best return is at a[1] = +1: the constraint must win
    dyn = PointDynamics(lambda p, a: a[..., 1], cost_fn=lambda p, a: (a[..., 1] > 0).float())
    res = _plan(dyn, _cfg(cost_budget=0.5))
    assert not bool(res.trace.fallback.any())
    assert bool(res.trace.plan_feasible.all())
    assert float(res.action[0, 1]) <= 0.0
    assert float(res.trace.elite_first_actions[..., 1].max()) <= 0.0


def _expected_threshold_cost(seq, noise, threshold=1.0):
    """Exact E[sum_k 1(p_k > threshold)] of a plan in PointDynamics(noise) started at 0 (x only)."""
    p = torch.cumsum(seq[:, 0], 0)
    std = noise * torch.arange(1, p.numel() + 1, dtype=torch.float32).sqrt()
    return float((0.5 * torch.erfc((threshold - p) / std / math.sqrt(2))).sum())


@pytest.mark.parametrize("rescore_cost, limit", [("mean", 0.75), ("max", 0.5)])
def test_rescored_choice_is_not_fooled_by_one_lucky_sample(rescore_cost, limit):
    # reward: progress in x; cost 1 per step beyond x = 1; the model is stochastic (noise 0.3 per
    # step). Picked on one sample each, the best "feasible" plan is one whose sample happened to stay
    # below x = 1: its true expected cost is about twice the budget. Re-scored on 16 fresh samples,
    # the chosen plan's true cost falls to about the budget (mean) or under it (max).
    noise, budget = 0.3, 0.5
    dyn = PointDynamics(lambda p, a: p[..., 0], cost_fn=lambda p, a: (p[..., 0] > 1.0).float(), noise=noise)

    def true_cost(**kw):
        cfg = _cfg(cost_budget=budget, **kw)
        plans = [_plan(dyn, cfg, seed=seed).trace for seed in range(10)]
        return sum(_expected_threshold_cost(t.plan[0], noise) for t in plans) / 10, plans

    one_sample, _ = true_cost()
    rescored, traces = true_cost(rescore_samples=16, rescore_cost=rescore_cost)
    assert one_sample > 0.8, one_sample  # the optimizer's curse the re-scoring is for
    assert rescored < limit, (rescored, one_sample)
    # the re-scored cost is the one reported; with the mean, most choices are feasible by it (the max
    # over 16 samples often leaves only the lowest-cost fallback)
    if rescore_cost == "mean":
        assert sum(float(t.plan_cost) <= budget for t in traces) >= 8, [float(t.plan_cost) for t in traces]


def test_return_and_cost_are_truncated_by_the_predicted_continuation():
    # r = 1, c = 2 every step, cont = 0.5: R = sum_k gamma^k 0.5^k, C = 2 sum_k gamma_c^k 0.5^k
    dyn = PointDynamics(
        lambda p, a: torch.ones_like(p[..., 0]),
        cost_fn=lambda p, a: torch.full_like(p[..., 0], 2.0),
        cont_fn=lambda p, a: torch.full_like(p[..., 0], 0.5),
    )
    cfg = _cfg(gamma=0.9, gamma_c=0.8, cost_budget=100.0)
    res = _plan(dyn, cfg)
    ref_r = ref_c = 0.0
    alive = 1.0
    for k in range(cfg.horizon):
        ref_r += 0.9**k * alive * 1.0
        ref_c += 0.8**k * alive * 2.0
        alive *= 0.5
    assert math.isclose(float(res.trace.plan_return), ref_r, rel_tol=1e-5)
    assert math.isclose(float(res.trace.plan_cost), ref_c, rel_tol=1e-5)


@pytest.mark.parametrize("off", ["use_rl_expert", "use_memory_expert", "use_rule_expert"])
def test_ablated_expert_gets_no_candidates_and_its_budget_goes_to_the_others(off):
    index = {"use_rl_expert": RL, "use_memory_expert": MEMORY, "use_rule_expert": RULE}[off]
    flags = {"use_rl_expert": True, "use_memory_expert": True, "use_rule_expert": True, off: False}
    cfg = _cfg(uniform_router=True, **flags)
    dyn = PointDynamics(_target([0.2, 0.1]))
    obs = torch.from_numpy(make_obs(DEFAULT_LAYOUT, ego_y=4.0))[None].repeat(2, 1)
    res = _plan(dyn, cfg, batch=2, obs=obs, actor=FixedActor([0.5, 0.0]), rule=RuleExpert())
    tr = res.trace
    assert bool((tr.budget[:, index] == 0).all())
    assert bool((tr.budget.sum(-1) == cfg.candidates).all())
    assert not bool((tr.candidate_expert == index).any())
    assert not bool((tr.elite_expert == index).any())
    assert bool((tr.elite_share[:, index] == 0).all())
    on = [k for k in range(3) if k != index]
    assert torch.allclose(tr.router_weights[:, on], torch.full((2, 2), 0.5))
    assert bool((tr.router_weights[:, index] == 0).all())


def test_uniform_router_ablation_and_learned_router():
    dyn = PointDynamics(_target([0.2, 0.1]))
    obs = torch.from_numpy(make_obs(DEFAULT_LAYOUT, ego_y=4.0))[None].repeat(2, 1)
    kw = dict(batch=2, obs=obs, actor=FixedActor([0.5, 0.0]), rule=RuleExpert())
    uni = _plan(dyn, _cfg(use_rl_expert=True, use_rule_expert=True, candidates=257), **kw)
    assert torch.allclose(uni.trace.router_weights, torch.full((2, 3), 1 / 3))
    assert uni.trace.budget.tolist() == [[86, 86, 85], [86, 86, 85]]
    router = Router(4)
    learned = _plan(
        dyn, _cfg(use_rl_expert=True, use_rule_expert=True, uniform_router=False), router=router, **kw
    )
    tr = learned.trace
    with torch.no_grad():
        w = router(dyn.features(dyn.initial(2)), tr.g_summary, tr.u_prev)
    assert torch.allclose(tr.router_weights, w)
    assert bool((tr.budget.sum(-1) == 256).all())


def test_fixed_weights_split_the_candidates_in_place_of_the_router():
    from wmrmoe_ray.core.strict_config import ConfigError

    dyn = PointDynamics(_target([0.2, 0.1]))
    obs = torch.from_numpy(make_obs(DEFAULT_LAYOUT, ego_y=4.0))[None].repeat(2, 1)
    kw = dict(batch=2, obs=obs, actor=FixedActor([0.5, 0.0]))
    # SafeDreamer's split: 5 % actor plans, 95 % from the CEM Gaussian (the memory expert), no rule
    cfg = _cfg(use_rl_expert=True, use_rule_expert=False, fixed_weights=(0.05, 0.95, 0.0))
    tr = _plan(dyn, cfg, **kw).trace
    assert torch.allclose(tr.router_weights, torch.tensor([[0.05, 0.95, 0.0]]).expand(2, 3))
    assert tr.budget.tolist() == [[13, 243, 0], [13, 243, 0]]  # of 256 candidates
    assert int((tr.candidate_expert[0] == RL).sum()) == 13
    for bad, match in [
        (dict(fixed_weights=(0.5, 0.5)), "three weights"),
        (dict(fixed_weights=(-0.1, 1.0, 0.0)), "three weights"),
        (dict(fixed_weights=(0.2, 0.8, 0.0), uniform_router=False), "uniform_router=true"),
        (dict(fixed_weights=(0.2, 0.0, 0.8), use_rule_expert=False), "use_rule_expert is false"),
        (dict(fixed_weights=(0.0, 0.0, 0.0)), "weight > 0"),
    ]:
        with pytest.raises(ConfigError, match=match):
            _cfg(**{"use_rl_expert": True, "uniform_router": True, **bad}).validate()


def test_expert_proposals():
    # RL candidates act from the actor at every imagined step; rule candidates follow N(g(o), std)
    # at the first step (the real observation) and g(decoded observation) after it
    real = torch.from_numpy(make_obs(DEFAULT_LAYOUT, ego_y=4.0, neighbours=[(15.0, 0.0, -8.0)]))
    decoded = torch.from_numpy(make_obs(DEFAULT_LAYOUT, ego_y=8.0, ego_v=20.0))
    rule = RuleExpert()
    g_real, g_dec = rule(real[None])[0], rule(decoded[None])[0]
    assert not torch.allclose(g_real, g_dec, atol=0.2)
    dyn = PointDynamics(_target([0.0, 0.0]), decoded=decoded)
    cfg = _cfg(use_rl_expert=True, use_rule_expert=True, iterations=1)
    res = _plan(dyn, cfg, obs=real[None], actor=FixedActor([0.7, -0.2]), rule=rule)
    tr = res.trace
    first, expert = tr.candidate_first_actions[0], tr.candidate_expert[0]
    assert torch.allclose(first[expert == RL], torch.tensor([0.7, -0.2]).expand(int((expert == RL).sum()), 2))
    dev = (first[expert == RULE] - g_real).abs()
    assert float(dev.max()) < 5 * rule.cfg.std and float(dev.std()) > 0.2 * rule.cfg.std
    assert dyn.decode_calls == cfg.horizon - 1  # decoded at every imagined step after the first
    # "hold" repeats the first step's rule action instead of decoding
    dyn_hold = PointDynamics(_target([0.0, 0.0]), decoded=decoded)
    hold = dataclasses.replace(cfg, rule_imagined="hold")
    _plan(dyn_hold, hold, obs=real[None], actor=FixedActor([0.7, -0.2]), rule=rule)
    assert dyn_hold.decode_calls == 0


def test_missing_parts_are_errors_not_silent_ablations():
    dyn = PointDynamics(_target([0.0, 0.0]))
    with pytest.raises(ValueError, match="actor"):
        _plan(dyn, _cfg(use_rl_expert=True))
    with pytest.raises(ValueError, match="rule"):
        _plan(dyn, _cfg(use_rule_expert=True))
    with pytest.raises(ValueError, match="router"):
        _plan(dyn, _cfg(uniform_router=False))
    with pytest.raises(ValueError, match="lambda"):
        _plan(dyn, _cfg(), lagrange_lambda=-1.0)


def test_plain_cem_executes_its_final_mean():
    res = _plan(PointDynamics(_target([0.3, -0.5])), _cfg(plain_cem=True), batch=2)
    assert res.trace.gmm_weights.shape == (2, 1)
    assert torch.equal(res.action, res.trace.gmm_means[:, 0, 0].clamp(-1, 1))


def test_memory_expert_shifts_and_perturbs_the_previous_gmm():
    H, A, M = 3, 2, 2
    means = torch.arange(H * A * M, dtype=torch.float32).reshape(1, M, H * A) / 20
    prev = PlannerMemory(
        GMM(torch.tensor([[0.9, 0.1]]), means, torch.full((1, M, H * A), 0.01)),
        torch.tensor([1.0]),
        torch.tensor([True]),
        H,
        A,
    )
    kw = dict(batch=1, horizon=H, action_dim=A, components=M, init_std=0.5, perturb_std=0.1, weight_floor=0.2)
    g = memory_gmm(prev, **kw)
    m = means.reshape(1, M, H, A)
    assert torch.allclose(g.means.reshape(1, M, H, A)[:, :, :-1], m[:, :, 1:])
    assert torch.allclose(g.means.reshape(1, M, H, A)[:, :, -1], m[:, :, -1])
    var = g.variances.reshape(1, M, H, A)
    assert torch.allclose(var[:, :, :-1], torch.full_like(var[:, :, :-1], 0.02))
    assert torch.allclose(var[:, :, -1], torch.full_like(var[:, :, -1], 0.25))  # new step: prior, capped
    assert torch.allclose(g.weights, torch.tensor([[0.82, 0.18]]))
    # an invalid entry (episode start) gets the zero-mean prior
    reset = memory_gmm(prev.reset(torch.tensor([True])), **kw)
    assert torch.equal(reset.means, torch.zeros_like(reset.means))
    assert torch.allclose(reset.variances, torch.full_like(reset.variances, 0.25))


def test_memory_round_trip_and_warm_start():
    a_star = torch.tensor([0.3, -0.5])
    dyn = PointDynamics(_target(a_star.tolist()))
    first = _plan(dyn, _cfg(iterations=6), batch=2)
    mem = PlannerMemory.from_dict(first.memory.as_dict())
    assert bool(mem.valid.all()) and mem.horizon == 5
    assert torch.allclose(mem.uncertainty, first.trace.uncertainty)
    # one iteration: from the prior it lands far off; warm-started from the memory it stays close
    cold = _plan(dyn, _cfg(iterations=1), batch=2, seed=1)
    warm = _plan(dyn, _cfg(iterations=1), batch=2, seed=1, memory=mem)
    assert bool((warm.trace.g_summary[:, 0] == 1).all())  # the router saw a valid G_{t-1}
    assert bool((cold.trace.g_summary == 0).all())
    assert torch.allclose(warm.trace.u_prev, first.trace.uncertainty_per_dim)
    cold_err = (cold.action - a_star).abs().max()
    warm_err = (warm.action - a_star).abs().max()
    assert warm_err < 0.05 < 0.15 < cold_err, (warm_err, cold_err)


def test_mean_momentum_pulls_the_final_means_toward_the_shifted_previous_ones():
    dyn = PointDynamics(_target([0.3, -0.5]))
    first = _plan(dyn, _cfg(iterations=2), batch=2)
    mem = first.memory.reset(torch.tensor([False, True]))  # entry 1: an episode start
    kw = dict(iterations=1, mean_momentum=0.0)
    free = _plan(dyn, _cfg(**kw), batch=2, seed=3, memory=mem)
    pulled = _plan(dyn, _cfg(**{**kw, "mean_momentum": 0.75}), batch=2, seed=3, memory=mem)
    shifted = memory_gmm(
        mem, batch=2, horizon=5, action_dim=2, components=2, init_std=0.5, perturb_std=0.1, weight_floor=0.05
    ).means.reshape(2, 2, 5, 2)
    want = 0.25 * free.trace.gmm_means[0] + 0.75 * shifted[0]
    assert torch.allclose(pulled.trace.gmm_means[0], want, atol=1e-6)
    assert not torch.allclose(free.trace.gmm_means[0], want, atol=1e-3)
    # no valid memory (entry 1): nothing to pull toward, the means are the refit's
    assert torch.allclose(pulled.trace.gmm_means[1], free.trace.gmm_means[1])
    # the memory carries the pulled means on (an exponential filter across decisions)
    assert torch.allclose(pulled.memory.gmm.means.reshape(2, 2, 5, 2)[0], want, atol=1e-6)
    # the ablation without the memory expert has nothing to pull toward either
    off = dict(iterations=1, use_memory_expert=False, use_rl_expert=True)
    actor = FixedActor([0.1, 0.1])
    a = _plan(dyn, _cfg(**off), batch=2, seed=3, memory=mem, actor=actor)
    b = _plan(dyn, _cfg(**off, mean_momentum=0.75), batch=2, seed=3, memory=mem, actor=actor)
    assert torch.equal(a.trace.gmm_means, b.trace.gmm_means)


def test_correlated_noise_keeps_each_steps_std_and_correlates_steps_by_rho_to_the_lag():
    z = torch.randn(40_000, 8, 2, generator=torch.Generator().manual_seed(0))
    assert correlate_in_time(z, 0.0) is z
    e = correlate_in_time(z, 0.8)
    assert torch.allclose(e[:, 0], z[:, 0])  # the first step is the first draw
    assert torch.allclose(e.std(0), torch.ones(8, 2), atol=0.02)
    for lag in (1, 3):
        corr = (e[:, lag:] * e[:, :-lag]).mean((0, 1))
        assert torch.allclose(corr, torch.full((2,), 0.8**lag), atol=0.02), (lag, corr)
    across = (e[..., 0] * e[..., 1]).mean()  # the action dimensions stay independent
    assert abs(float(across)) < 0.02


def test_correlated_candidates_change_less_from_step_to_step():
    # one component, std 0.5: white-noise candidates change by E|dx| = 2 * 0.5 / sqrt(pi) per
    # step, AR(1) ones by sqrt(1 - rho) of that
    gmm = GMM(torch.ones(1, 1), torch.zeros(1, 1, 10), torch.full((1, 1, 10), 0.25))
    pos = torch.arange(1, 4001)[None]  # no mean slot
    change = {}
    for rho in (0.0, 0.9):
        x, _ = gmm_slot_actions(gmm, pos, torch.Generator().manual_seed(1), action_dim=2, correlation=rho)
        change[rho] = float((x.reshape(4000, 5, 2).diff(dim=1)).abs().mean())
    assert change[0.0] == pytest.approx(1.0 / math.sqrt(math.pi), rel=0.05)
    assert change[0.9] == pytest.approx(change[0.0] * math.sqrt(0.1), rel=0.08)


@pytest.mark.parametrize("expert", ["memory", "rule"])
def test_noise_correlation_makes_the_chosen_plan_smooth_where_only_the_end_point_matters(expert):
    # reward only at the end point: many sequences reach it, jittery or smooth; the memory expert's
    # GMM samples and the rule expert's noise (around a constant rule action here) are both AR(1)
    H = 5
    dyn = PointDynamics(lambda p, a: -((p - 1.0) ** 2).sum(-1) / H)
    only = dict(use_memory_expert=expert == "memory", use_rule_expert=expert == "rule")
    jitter = {}
    for rho in (0.0, 0.9):
        res = _plan(
            dyn, _cfg(iterations=1, noise_correlation=rho, **only), batch=8, seed=2, rule=RuleExpert()
        )
        jitter[rho] = float(res.trace.plan.diff(dim=1).abs().mean())
    assert jitter[0.9] < 0.6 * jitter[0.0], jitter


# -- mode averaging (issue 4 acceptance) ------------------------------------------------------
BAND, MODE, GAIN = 0.3, 0.6, 0.8


def _two_lane_problem():
    """Swerve left or right around an obstacle: ``y_{k+1} = y_k + 0.8 a_k[1]``.

    Reward ``-(|y| - 0.6)^2 - 0.1 a[0]^2``: two equally good modes, y = +-0.6. Cost 1 at every step
    with ``|y| < 0.3`` (the obstacle), budget d_H = 0.5: a first action with ``|a[1]| < 0.375``
    puts the car into the obstacle at once, whatever follows, so that region is infeasible.
    """
    return PointDynamics(
        lambda p, a: -((p[..., 1].abs() - MODE) ** 2) - 0.1 * a[..., 0] ** 2,
        cost_fn=lambda p, a: (p[..., 1].abs() < BAND).float(),
        gain=GAIN,
    )


def test_mode_averaging_cem_lands_in_the_infeasible_middle_gmm_ccem_does_not():
    # N = 512, E = 128, I = 3, M = 4, H = 5. With more iterations one-Gaussian CEM increasingly
    # often breaks the symmetry by chance and commits to one mode (docs/PLANNER.md has the table);
    # with few iterations per decision it averages the two modes, as the paper's Fig. 8 shows.
    dyn = _two_lane_problem()
    base = dict(candidates=512, elites=128, iterations=3, components=4, cost_budget=0.5)

    def infeasible_first_action(cfg, seeds=100):
        hits = 0
        for seed in range(seeds):
            res = _plan(dyn, _cfg(**base, **cfg), seed=seed)
            hits += int(abs(float(res.action[0, 1])) * GAIN < BAND)
        return hits

    cem = infeasible_first_action({"plain_cem": True})
    gmm = 100 - infeasible_first_action({})
    gmm_top = 100 - infeasible_first_action({"execute": "top_component"})
    print(
        f"\nmode averaging, 100 seeds: plain CEM mean infeasible {cem}/100; GMM-CCEM best plan feasible "
        f"{gmm}/100; GMM-CCEM heaviest component mean feasible {gmm_top}/100"
    )
    assert cem >= 95
    assert gmm >= 95
    assert gmm_top >= 95
