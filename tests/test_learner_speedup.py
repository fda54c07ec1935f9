"""The learner's losses and gradients against a reference copy of the per-step code they replaced.

``RSSMWorldModel.observe`` / ``loss``, ``LongTermExpert.imagine`` / ``losses`` compute the
world-model ELBO, the critic and actor losses in rearranged form (batched outside the sequential
loops, one critic evaluation for both expert losses, fewer operations per step). The reference
below is the straightforward formulation: every step through ``img_in``, the GRU and the prior and
posterior heads, a categorical draw by ``sample_onehot`` from the softmax of the unimix
log-probabilities, every head and critic called on the slices it reads. Both draw the same random
numbers from the global generator in the same order, so on a fixed batch they must give the same
losses, metrics and parameter gradients up to float32 rounding.
"""

from __future__ import annotations

import math

import pytest
import torch
from torch.nn import functional as F

from wmrmoe_ray.core.config import MethodConfig, build_parts
from wmrmoe_ray.core.networks import categorical_kl, mode_onehot, sample_onehot, symlog, unimix_logits
from wmrmoe_ray.core.returns import discount_weights, lambda_return
from wmrmoe_ray.core.router import gate_loss

LAMBDA = 0.7


pytestmark = pytest.mark.usefixtures("one_thread")


# -- the reference -----------------------------------------------------------------------------
def ref_logits(wm, flat):
    cfg = wm.cfg
    return unimix_logits(flat.reshape(*flat.shape[:-1], cfg.stoch_groups, cfg.stoch_classes), cfg.unimix)


def ref_draw(logits, sample):
    return sample_onehot(logits) if sample else mode_onehot(logits)


def ref_gru(cell, x, h):
    parts = cell.norm(cell.linear(torch.cat([x, h], -1)))
    reset, cand, update = parts.chunk(3, dim=-1)
    reset = torch.sigmoid(reset)
    cand = torch.tanh(reset * cand)
    update = torch.sigmoid(update - 1.0)
    return update * cand + (1.0 - update) * h


def ref_img_step(wm, state, action, sample=True):
    stoch = state["stoch"]
    x = wm.img_in(torch.cat([stoch.reshape(*stoch.shape[:-2], -1), action], -1))
    deter = ref_gru(wm.gru, x, state["deter"])
    logits = ref_logits(wm, wm.prior_net(deter))
    return {"deter": deter, "stoch": ref_draw(logits, sample), "logits": logits}


def ref_initial_state(wm, b):
    deter = torch.tanh(wm.h0).expand(b, -1)
    logits = ref_logits(wm, wm.prior_net(deter))
    return {"deter": deter, "stoch": mode_onehot(logits), "logits": logits}


def ref_observe(wm, obs, prev_action, is_first):
    b, t = is_first.shape
    state = ref_initial_state(wm, b)
    embed = wm.encoder(symlog(obs))
    posts, priors = [], []
    for i in range(t):
        s, a = state, prev_action[:, i]
        first = is_first[:, i].to(a.dtype)
        if bool(first.any()):
            init = ref_initial_state(wm, b)
            s = {}
            for key, value in state.items():
                m = first.reshape(b, *([1] * (value.dim() - 1)))
                s[key] = value * (1.0 - m) + init[key] * m
            a = a * (1.0 - first[:, None])
        prior = ref_img_step(wm, s, a)
        logits = ref_logits(wm, wm.post_net(torch.cat([prior["deter"], embed[:, i]], -1)))
        state = {"deter": prior["deter"], "stoch": sample_onehot(logits), "logits": logits}
        posts.append(state)
        priors.append(prior)

    def stack(states):
        return {k: torch.stack([s[k] for s in states], dim=1) for k in states[0]}

    return stack(posts), stack(priors)


def ref_predict(wm, feat):
    reward = wm.reward_bins.mean(wm.reward_head(feat))
    cost = wm.cost_bins.mean(wm.cost_head(feat), wm._cost_shift)
    cont = torch.sigmoid(wm.cont_head(feat).squeeze(-1))
    return reward, cost, cont


def ref_wm_loss(wm, batch, drop=()):
    cfg = wm.cfg
    obs, reward, cost, cont = batch["obs"], batch["reward"], batch["cost"], batch["cont"]
    posts, priors = ref_observe(wm, obs, batch["prev_action"], batch["is_first"])
    feat = wm.features(posts)
    recon = (wm.decoder(feat) - symlog(obs)).pow(2).sum(-1)
    reward_l = wm.reward_bins.loss(wm.reward_head(feat), reward)
    cost_w = torch.where(cost >= cfg.cost_pos_threshold, cfg.cost_pos_weight, 1.0)
    cost_l = wm.cost_bins.loss(wm.cost_head(feat), cost) * cost_w
    cont_logit = wm.cont_head(feat).squeeze(-1)
    cont_l = F.binary_cross_entropy_with_logits(cont_logit, cont, reduction="none")
    kl_dyn = categorical_kl(posts["logits"].detach(), priors["logits"])
    kl_rep = categorical_kl(posts["logits"], priors["logits"].detach())
    terms = {
        "recon": (cfg.recon_weight, recon),
        "reward": (cfg.reward_weight, reward_l),
        "cost": (cfg.cost_weight, cost_l),
        "cont": (cfg.cont_weight, cont_l),
        "kl_dyn": (cfg.kl_dyn, kl_dyn.clamp(min=cfg.free_nats)),
        "kl_rep": (cfg.kl_rep, kl_rep.clamp(min=cfg.free_nats)),
    }
    total = sum(w * v.mean() for k, (w, v) in terms.items() if k not in drop)
    with torch.no_grad():
        pred_r, pred_c, pred_cont = ref_predict(wm, feat)
        metrics = {f"wm/{k}": float(v.mean()) for k, (_, v) in terms.items()}
        metrics |= {
            "wm/loss": float(total.detach()),
            "wm/kl": float(kl_dyn.mean()),
            "wm/reward_mae": float((pred_r - reward).abs().mean()),
            "wm/cost_mae": float((pred_c - cost).abs().mean()),
            "wm/cont_acc": float(((pred_cont > 0.5) == (cont > 0.5)).float().mean()),
            "wm/post_entropy": float(_entropy(posts["logits"]).mean()),
            "wm/prior_entropy": float(_entropy(priors["logits"]).mean()),
        }
    return total, metrics, {k: v.detach() for k, v in posts.items()}


def _entropy(logits):
    return -(torch.softmax(logits, -1) * logits).sum(-1).sum(-1)


def ref_log_prob(u, mean, std):
    gauss = -0.5 * ((u - mean) / std) ** 2 - torch.log(std) - 0.5 * math.log(2 * math.pi)
    log_det = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
    return (gauss - log_det).sum(-1)


def ref_imagine(wm, expert, start):
    cfg = expert.cfg
    state = {k: v.detach() for k, v in start.items()}
    params = [p for p in wm.parameters() if p.requires_grad]
    for p in params:
        p.requires_grad_(False)
    try:
        feats, actions, logps = [wm.features(state)], [], []
        for _ in range(cfg.horizon):
            mean, raw = expert.actor.net(feats[-1]).chunk(2, dim=-1)
            std = cfg.min_std + (cfg.max_std - cfg.min_std) * torch.sigmoid(raw + 2.0)
            u = mean + std * torch.randn(mean.shape)
            a = torch.tanh(u)
            state = ref_img_step(wm, state, a, cfg.imagine_sample)
            feats.append(wm.features(state))
            actions.append(a)
            logps.append(ref_log_prob(u, mean, std))
        feat = torch.stack(feats, dim=1)
        reward, cost, cont = ref_predict(wm, feat[:, 1:])
    finally:
        for p in params:
            p.requires_grad_(True)
    return {"feat": feat, "log_prob": torch.stack(logps, 1), "reward": reward, "cost": cost, "cont": cont}


def ref_critic_loss(expert, traj, drop=()):
    cfg = expert.cfg
    feat = traj["feat"].detach()
    reward, cost, cont = (traj[k].detach() for k in ("reward", "cost", "cont"))
    with torch.no_grad():
        ret_r = lambda_return(reward, expert.target_r(feat[:, 1:]).squeeze(-1), cont, cfg.gamma, cfg.lam)
        ret_c = lambda_return(cost, expert.target_c(feat[:, 1:]).squeeze(-1), cont, cfg.gamma_c, cfg.lam)
        alive = discount_weights(cont, 1.0)
    v_r = expert.critic_r(feat[:, :-1]).squeeze(-1)
    v_c = expert.critic_c(feat[:, :-1]).squeeze(-1)
    err = (v_r - ret_r) ** 2 + (0.0 if "critic_cost" in drop else (v_c - ret_c) ** 2)
    loss = 0.5 * (alive * err).sum() / alive.sum().clamp(min=1.0)
    v_r, v_c = v_r.detach(), v_c.detach()
    metrics = {
        "critic/loss": float(loss.detach()),
        "critic/reward_value": float(v_r.mean()),
        "critic/cost_value": float(v_c.mean()),
        "critic/reward_return": float(ret_r.mean()),
        "critic/cost_return": float(ret_c.mean()),
        "critic/cost_value_start": float(v_c[:, 0].mean()),
    }
    return loss, metrics


def ref_actor_loss(expert, traj, lam, drop=()):
    cfg = expert.cfg
    w = discount_weights(traj["cont"].detach(), cfg.gamma)
    ent = -traj["log_prob"]
    critics = [*expert.critic_r.parameters(), *expert.critic_c.parameters()]
    for p in critics:
        p.requires_grad_(False)
    v_r = expert.critic_r(traj["feat"][:, 1:]).squeeze(-1)
    v_c = expert.critic_c(traj["feat"][:, 1:]).squeeze(-1)
    for p in critics:
        p.requires_grad_(True)
    if cfg.actor_objective == "value":
        keep = traj["cont"].detach()
        gain_r, gain_c = keep * v_r, keep * v_c
    else:
        gain_r = lambda_return(traj["reward"], v_r, traj["cont"], cfg.gamma, cfg.lam)
        gain_c = lambda_return(traj["cost"], v_c, traj["cont"], cfg.gamma_c, cfg.lam)
    eta = 0.0 if "actor_entropy" in drop else cfg.entropy
    objective = w * (gain_r - lam * gain_c + eta * ent)
    loss = -objective.sum(-1).mean() / traj["log_prob"].shape[1]
    with torch.no_grad():
        mean_raw = expert.actor.net(traj["feat"][:, :-1])
        std = cfg.min_std + (cfg.max_std - cfg.min_std) * torch.sigmoid(mean_raw.chunk(2, -1)[1] + 2.0)
        metrics = {
            "actor/loss": float(loss.detach()),
            "actor/entropy": float(ent.mean()),
            "actor/reward_gain": float(gain_r.mean()),
            "actor/cost_gain": float(gain_c.mean()),
            "actor/std": float(std.mean()),
            "actor/lambda": float(lam),
            "actor/imag_reward": float(traj["reward"].mean()),
            "actor/imag_cost": float(traj["cost"].mean()),
        }
    return loss, metrics


# -- one update's losses, as the learner computes them ------------------------------------------
def make_batch(cfg, b, t, seed=0):
    g = torch.Generator().manual_seed(seed)
    is_first = torch.zeros(b, t, dtype=torch.bool)
    is_first[:, 0] = True
    is_first[0, t // 2] = True  # episodes that start inside the windows
    is_first[b - 1, t // 3] = is_first[b - 1, t // 3 + 1] = True
    cost = torch.rand(b, t, generator=g) * 0.2
    cost[1, 3] = 5.0  # a collision: up-weighted cost loss
    cont = torch.ones(b, t)
    cont[1, 3] = 0.0
    return {
        "obs": torch.rand(b, t, cfg.world_model.obs_dim, generator=g) * 2 - 1,
        "prev_action": torch.rand(b, t, cfg.world_model.action_dim, generator=g) * 2 - 1,
        "reward": torch.randn(b, t, generator=g),
        "cost": cost,
        "cont": cont,
        "is_first": is_first,
    }


def router_inputs(n, seed=1):
    g = torch.Generator().manual_seed(seed)
    share = torch.rand(n, 3, generator=g)
    return (
        torch.randn(n, 7, generator=g),
        torch.rand(n, generator=g),
        share / share.sum(-1, keepdim=True),
        torch.rand(n, generator=g),
        torch.randn(n, generator=g),
    )


def update_losses(parts, batch, starts, reference, drop=()):
    """``({"wm", "critic", "actor", "router"}: loss, metrics, {param name: grad}, next uniform)``."""
    wm, expert, router = parts.world_model, parts.expert, parts.router
    for m in (wm, expert, router):
        m.zero_grad(set_to_none=True)
    torch.manual_seed(123)
    if reference:
        wm_loss, metrics, posts = ref_wm_loss(wm, batch, drop)
    else:
        wm_loss, metrics, posts = wm.loss(batch)
    start = {k: v.reshape(-1, *v.shape[2:]) for k, v in posts.items()}
    pick = torch.randperm(start["deter"].shape[0])[:starts]
    imag_start = {k: v[pick] for k, v in start.items()}
    if reference:
        traj = ref_imagine(wm, expert, imag_start)
        critic, c_metrics = ref_critic_loss(expert, traj, drop)
        actor, a_metrics = ref_actor_loss(expert, traj, LAMBDA, drop)
    else:
        traj = expert.imagine(wm, imag_start)
        critic, actor, c_metrics = expert.losses(traj, torch.tensor(LAMBDA))
        a_metrics = {}
    feat = wm.features(start).detach()
    route, r_metrics = gate_loss(router, feat, *router_inputs(feat.shape[0]))
    (wm_loss + critic + actor + route).backward()
    grads = {
        f"{part}.{name}": p.grad.clone()
        for part, mod in (("wm", wm), ("expert", expert), ("router", router))
        for name, p in mod.named_parameters()
        if p.grad is not None
    }
    losses = {
        "wm": wm_loss.detach(),
        "critic": critic.detach(),
        "actor": actor.detach(),
        "router": route.detach(),
    }
    return losses, metrics | c_metrics | a_metrics | r_metrics, grads, torch.rand(4)


def mismatches(new, ref, rtol=1e-4):
    """What differs beyond float32 rounding between two :func:`update_losses` results."""
    (l_new, m_new, g_new, r_new), (l_ref, m_ref, g_ref, r_ref) = new, ref
    bad = [k for k in l_ref if not torch.allclose(l_new[k], l_ref[k], rtol=rtol, atol=1e-6)]
    if set(m_new) != set(m_ref):
        bad.append(f"metric keys {set(m_new) ^ set(m_ref)}")
    bad += [
        k for k in m_ref if k in m_new and not math.isclose(m_new[k], m_ref[k], rel_tol=rtol, abs_tol=1e-6)
    ]
    if set(g_new) != set(g_ref):
        bad.append(f"gradients of {set(g_new) ^ set(g_ref)}")
    for k in g_ref:
        scale = float(g_ref[k].abs().max())
        if k in g_new and float((g_new[k] - g_ref[k]).abs().max()) > rtol * scale + 1e-7:
            bad.append(k)
    if not torch.equal(r_new, r_ref):
        bad.append("random numbers drawn")
    return bad


def build(preset="debug", seed=0, **overrides):
    cfg = MethodConfig.from_preset(preset, overrides)
    torch.manual_seed(seed)
    return cfg, build_parts(cfg)


CASES = {
    "debug": ("debug", {}),
    "no_unimix": ("debug", {"world_model": {"unimix": 0.0}}),
    "mode_imagination": ("debug", {"expert": {"imagine_sample": False}}),
    "lambda_return_actor": ("debug", {"expert": {"actor_objective": "lambda_return"}}),
    "separate_cost_discount": ("debug", {"expert": {"gamma_c": 0.9}}),
    "cpu_sizes": ("cpu", {}),
}


@pytest.mark.parametrize("case", list(CASES))
def test_losses_and_gradients_match_the_reference(case):
    preset, overrides = CASES[case]
    cfg, parts = build(preset, **overrides)
    b, t = (4, 32) if preset == "cpu" else (4, 12)
    batch = make_batch(cfg, b, t)
    starts = 64 if preset == "cpu" else 20
    new = update_losses(parts, batch, starts, reference=False)
    ref = update_losses(parts, batch, starts, reference=True)
    assert not mismatches(new, ref)
    trainable = {
        f"{part}.{name}"
        for part, mod in (("wm", parts.world_model), ("expert", parts.expert), ("router", parts.router))
        for name, p in mod.named_parameters()
        if p.requires_grad
    }
    assert set(new[2]) == trainable  # every loss reached its parameters


@pytest.mark.parametrize("term", ["kl_rep", "cost", "critic_cost", "actor_entropy"])
def test_the_comparison_sees_a_dropped_loss_term(term):
    cfg, parts = build("debug")
    batch = make_batch(cfg, 4, 12)
    new = update_losses(parts, batch, 20, reference=False)
    ref = update_losses(parts, batch, 20, reference=True, drop=(term,))
    assert mismatches(new, ref)


def test_observe_matches_the_reference_states_and_draws():
    cfg, parts = build("debug")
    wm = parts.world_model
    batch = make_batch(cfg, 4, 12)
    torch.manual_seed(5)
    posts, priors = wm.observe(batch["obs"], batch["prev_action"], batch["is_first"])
    after = torch.rand(3)
    torch.manual_seed(5)
    ref_posts, ref_priors = ref_observe(wm, batch["obs"], batch["prev_action"], batch["is_first"])
    assert torch.equal(after, torch.rand(3))
    for new, ref in ((posts, ref_posts), (priors, ref_priors)):
        assert torch.equal(new["stoch"].argmax(-1), ref["stoch"].argmax(-1))
        for k in ("deter", "stoch", "logits"):
            torch.testing.assert_close(new[k], ref[k], rtol=1e-5, atol=1e-6)


def test_expert_losses_route_each_gradient_like_the_separate_calls():
    cfg, parts = build("debug")
    wm, expert = parts.world_model, parts.expert
    batch = make_batch(cfg, 4, 12)
    _, _, posts = wm.loss(batch)
    start = {k: v.reshape(-1, *v.shape[2:]) for k, v in posts.items()}
    torch.manual_seed(0)
    traj = expert.imagine(wm, start)
    critic, actor, metrics = expert.losses(traj, LAMBDA)
    c_ref, c_metrics = expert.critic_loss(traj)
    a_ref, a_metrics = expert.actor_loss(traj, LAMBDA)
    torch.testing.assert_close(critic, c_ref)
    torch.testing.assert_close(actor, a_ref)
    assert metrics == pytest.approx(c_metrics | a_metrics, rel=1e-5, abs=1e-7)
    actor_params = expert.actor_parameters()
    critic_params = expert.critic_parameters()
    # the critic loss reaches the critics only, the actor loss the actor only (through the states)
    g = torch.autograd.grad(critic, actor_params + critic_params, retain_graph=True, allow_unused=True)
    assert all(x is None for x in g[: len(actor_params)])
    assert all(x is not None for x in g[len(actor_params) :])
    g = torch.autograd.grad(actor, actor_params + critic_params, allow_unused=True)
    assert all(x is not None for x in g[: len(actor_params)])
    assert all(x is None or float(x.abs().max()) == 0 for x in g[len(actor_params) :])
