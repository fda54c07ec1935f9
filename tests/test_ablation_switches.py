"""Each ablation switch removes what it names (the paper's Table III): with the switch off the
component must not act at all, so each test fails if it still does; the same test with the switch
on checks that the spy would have seen it."""

import dataclasses

import pytest
import torch

from wmrmoe_ray.core.agent import Agent
from wmrmoe_ray.core.config import MethodConfig, build_parts
from wmrmoe_ray.core.experts import MEMORY, RL, RULE
from wmrmoe_ray.core.layout import DEFAULT_LAYOUT
from wmrmoe_ray.core.planner import plan
from wmrmoe_ray.core.router import Router
from wmrmoe_ray.core.rule_expert import RuleExpert
from wmrmoe_ray.tune.spec import ABLATIONS

from .conftest import make_obs

pytestmark = pytest.mark.usefixtures("one_thread")


class Spy:
    """Counts the rows a callable is applied to."""

    def __init__(self, monkeypatch, owner, name):
        self.rows = 0
        real = getattr(owner, name)
        spy = self

        def wrapped(self_, x, *a, **kw):
            spy.rows += int(x.reshape(-1, x.shape[-1]).shape[0])
            return real(self_, x, *a, **kw)

        monkeypatch.setattr(owner, name, wrapped)


def _obs(batch):
    one = make_obs(DEFAULT_LAYOUT, ego_y=4.0, neighbours=[(30.0, 0.0, -3.0)])
    return torch.from_numpy(one).float()[None].expand(batch, -1).contiguous()


def _agent_steps(planner, steps=3, batch=2, safety=None):
    over = {"planner": planner}
    if safety:
        over["safety"] = safety
    cfg = MethodConfig.from_preset("debug", over)
    torch.manual_seed(0)
    agent = Agent(build_parts(cfg), cfg)
    state, gen = agent.initial_state(batch), torch.Generator().manual_seed(0)
    first = torch.ones(batch, dtype=torch.bool)
    traces = []
    for _ in range(steps):
        _, state, trace = agent.step(state, _obs(batch), first, lagrange_lambda=1.0, generator=gen)
        traces.append(trace)
        first = torch.zeros(batch, dtype=torch.bool)
    return agent, traces


def _plans(planner, steps=3, batch=2, **kw):
    """Decisions of the debug preset's real parts, the memory carried; the traces."""
    cfg = MethodConfig.from_preset("debug", {"planner": planner})
    torch.manual_seed(0)
    parts = build_parts(cfg)
    state = parts.world_model.initial_state(batch)
    gen, memory, out = torch.Generator().manual_seed(0), None, []
    for _ in range(steps):
        res = plan(
            parts.world_model,
            state,
            _obs(batch),
            cfg.planner,
            generator=gen,
            actor=parts.expert.actor,
            rule=parts.rule,
            router=parts.router,
            memory=memory,
            critic=parts.expert.values,
            **kw,
        )
        memory = res.memory
        out.append(res)
    return out


@pytest.mark.parametrize("on", [True, False])
def test_without_the_rule_expert_idm_mobil_never_acts(monkeypatch, on):
    spy = Spy(monkeypatch, RuleExpert, "__call__")
    agent, traces = _agent_steps({"use_rule_expert": on})
    labels = [float(t["elite_share"][:, RULE].sum()) for t in traces]
    weights = [float(t["router_weights"][:, RULE].sum()) for t in traces]
    if on:
        assert spy.rows > 0 and max(weights) > 0.0
    else:  # no candidates, no fallback, no safety layer: IDM-MOBIL is never even evaluated
        assert spy.rows == 0 and max(labels) == 0.0 and max(weights) == 0.0
        assert agent.safety is None


@pytest.mark.parametrize("on", [True, False])
def test_without_the_rl_expert_the_actor_never_acts(monkeypatch, on):
    results = []

    def run():
        spy = Spy(monkeypatch, type(build_parts(MethodConfig.from_preset("debug")).expert.actor), "sample")
        results.extend(_plans({"use_rl_expert": on}))
        return spy

    spy = run()
    first_labels = torch.stack([r.trace.candidate_expert for r in results])
    if on:
        assert spy.rows > 0 and bool((first_labels == RL).any())
    else:
        assert spy.rows == 0 and not bool((first_labels == RL).any())
        assert float(torch.stack([r.trace.router_weights[:, RL] for r in results]).max()) == 0.0


@pytest.mark.parametrize("on", [True, False])
def test_without_the_memory_expert_the_previous_gmm_is_not_used(on):
    results = _plans({"use_memory_expert": on}, steps=3)
    labels = torch.stack([r.trace.candidate_expert for r in results[1:]])
    # one decision from the first decision's memory, and from a different, valid GMM in its place
    cfg = MethodConfig.from_preset("debug", {"planner": {"use_memory_expert": on}})
    torch.manual_seed(0)
    parts = build_parts(cfg)
    state = parts.world_model.initial_state(2)

    def decide(memory):
        return plan(
            parts.world_model,
            state,
            _obs(2),
            cfg.planner,
            generator=torch.Generator().manual_seed(1),
            memory=memory,
            actor=parts.expert.actor,
            rule=parts.rule,
            router=parts.router,
            critic=parts.expert.values,
        )

    mem = results[0].memory
    shifted = dataclasses.replace(
        mem, gmm=type(mem.gmm)(mem.gmm.weights, mem.gmm.means.flip(-1) * 0.5, mem.gmm.variances)
    )
    a, b = decide(mem), decide(shifted)
    same = torch.equal(a.trace.plan, b.trace.plan)
    if on:
        assert bool((labels == MEMORY).any()) and not same
    else:
        assert not bool((labels == MEMORY).any()) and same


@pytest.mark.parametrize("uniform", [False, True])
def test_without_the_router_the_gating_network_never_acts(monkeypatch, uniform):
    spy = Spy(monkeypatch, Router, "forward")
    results = _plans({"uniform_router": uniform})
    w = torch.stack([r.trace.router_weights for r in results])
    if uniform:
        assert spy.rows == 0 and torch.allclose(w, torch.full_like(w, 1.0 / 3.0))
    else:
        assert spy.rows > 0 and not torch.allclose(w, torch.full_like(w, 1.0 / 3.0))


@pytest.mark.parametrize("plain", [False, True])
def test_plain_cem_fits_one_gaussian_and_executes_its_mean(plain):
    res = _plans({"plain_cem": plain, "components": 2}, steps=1)[0]
    assert res.trace.gmm_weights.shape[-1] == (1 if plain else 2)
    if plain:
        assert torch.allclose(res.action, res.trace.gmm_means[:, 0, 0].clamp(-1, 1))


def test_every_named_ablation_is_a_switch_tested_here():
    switched = {k for over in ABLATIONS.values() for section in over.values() for k in section}
    assert switched <= {
        "use_rule_expert",
        "use_rl_expert",
        "use_memory_expert",
        "uniform_router",
        "plain_cem",
    }
