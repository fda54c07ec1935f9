import dataclasses

import pytest
import torch

from wmrmoe_ray.core.protocols import LatentDynamics, Prediction
from wmrmoe_ray.core.strict_config import ConfigError, from_mapping
from wmrmoe_ray.core.world_model import RSSMWorldModel, WorldModelConfig

TINY = WorldModelConfig(
    deter=16, stoch_groups=4, stoch_classes=4, hidden=16, layers=1, head_hidden=16, bins=15, seq_len=8
)
B, T, D, A = 3, 7, TINY.obs_dim, TINY.action_dim
WEIGHTS = {
    "recon": "recon_weight",
    "reward": "reward_weight",
    "cost": "cost_weight",
    "cont": "cont_weight",
    "kl_dyn": "kl_dyn",
    "kl_rep": "kl_rep",
}


pytestmark = pytest.mark.usefixtures("one_thread")


def make_batch(b=B, t=T, seed=0):
    g = torch.Generator().manual_seed(seed)
    is_first = torch.zeros(b, t, dtype=torch.bool)
    is_first[:, 0] = True
    is_first[0, 4] = True
    cost = torch.rand(b, t, generator=g)
    cost[1, 3] = 5.3  # a collision step
    cont = torch.ones(b, t)
    cont[1, 3] = 0.0
    return {
        "obs": torch.rand(b, t, D, generator=g) * 2 - 1,
        "prev_action": torch.rand(b, t, A, generator=g) * 2 - 1,
        "reward": torch.randn(b, t, generator=g),
        "cost": cost,
        "cont": cont,
        "is_first": is_first,
    }


def model(seed=0, cfg=TINY):
    torch.manual_seed(seed)
    return RSSMWorldModel(cfg)


def test_implements_the_protocol_and_shapes():
    wm = model()
    assert isinstance(wm, LatentDynamics)
    assert wm.feat_dim == 16 + 4 * 4
    s0 = wm.initial_state(B)
    assert s0["deter"].shape == (B, 16) and s0["stoch"].shape == (B, 4, 4)
    post, prior = wm.obs_step(s0, torch.zeros(B, A), torch.zeros(B, D), torch.ones(B, dtype=torch.bool))
    assert post["stoch"].shape == prior["stoch"].shape == (B, 4, 4)
    torch.testing.assert_close(post["stoch"].sum(-1), torch.ones(B, 4))
    batch = make_batch()
    posts, priors = wm.observe(batch["obs"], batch["prev_action"], batch["is_first"])
    for s in (posts, priors):
        assert s["deter"].shape == (B, T, 16) and s["stoch"].shape == (B, T, 4, 4)
    feat = wm.features(posts)
    assert feat.shape == (B, T, wm.feat_dim)
    pred = wm.predict(feat)
    assert isinstance(pred, Prediction)
    assert pred.reward.shape == pred.cost.shape == pred.cont.shape == (B, T)
    assert (pred.cost >= 0).all() and ((pred.cont >= 0) & (pred.cont <= 1)).all()
    dec = wm.decode(feat)
    assert dec.shape == (B, T, D) and dec.abs().max() <= 1.0
    # img_step over any leading shape, e.g. (B, N)
    s = {k: v[:, :1].expand(B, 5, *v.shape[2:]) for k, v in posts.items()}
    nxt = wm.img_step(s, torch.zeros(B, 5, A))
    assert nxt["deter"].shape == (B, 5, 16)
    roll = wm.rollout(s, torch.zeros(B, 5, 6, A))
    assert roll["stoch"].shape == (B, 5, 6, 4, 4)


def test_loss_finite_and_every_parameter_gets_a_gradient():
    # free bits off: below free_nats the KL is constant and the prior gets no gradient by design
    wm = model(cfg=dataclasses.replace(TINY, free_nats=0.0))
    total, metrics, posts = wm.loss(make_batch())
    assert torch.isfinite(total)
    for key in ("wm/loss", "wm/kl", "wm/recon", "wm/reward", "wm/cost", "wm/cont"):
        assert key in metrics and torch.isfinite(torch.tensor(metrics[key]))
    assert all(k.startswith("wm/") for k in metrics)
    assert not any(v.requires_grad for v in posts.values())
    total.backward()
    for name, p in wm.named_parameters():
        assert p.grad is not None, f"{name} got no gradient"
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, f"{name} got a zero gradient"


@pytest.mark.parametrize("term", list(WEIGHTS))
def test_zero_weight_gives_zero_loss_for_that_term(term):
    batch = make_batch()
    wm = model()
    torch.manual_seed(1)
    full, m_full, _ = wm.loss(batch)
    wm.cfg = dataclasses.replace(TINY, **{WEIGHTS[term]: 0.0})
    torch.manual_seed(1)
    without, m_without, _ = wm.loss(batch)
    weight = getattr(TINY, WEIGHTS[term])
    assert m_without[f"wm/{term}"] == pytest.approx(m_full[f"wm/{term}"])
    assert (full - without).item() == pytest.approx(weight * m_full[f"wm/{term}"], rel=1e-5, abs=1e-6)
    # only this term with a weight: the total is that term alone
    wm.cfg = dataclasses.replace(TINY, **{w: 0.0 for t, w in WEIGHTS.items() if t != term})
    torch.manual_seed(1)
    alone, _, _ = wm.loss(batch)
    assert alone.item() == pytest.approx(weight * m_full[f"wm/{term}"], rel=1e-5)


def test_zero_weight_head_gets_no_gradient():
    wm = model()
    wm.cfg = dataclasses.replace(TINY, cost_weight=0.0, reward_weight=0.0)
    total, _, _ = wm.loss(make_batch())
    total.backward()
    for head in (wm.cost_head, wm.reward_head):
        assert all(p.grad is None or p.grad.abs().max() == 0 for p in head.parameters())
    assert wm.cont_head.out.weight.grad.abs().sum() > 0


def test_all_zero_weights_give_zero_loss():
    wm = model()
    wm.cfg = dataclasses.replace(TINY, **{w: 0.0 for w in WEIGHTS.values()})
    total, _, _ = wm.loss(make_batch())
    assert total.item() == 0.0


def test_positive_cost_steps_are_up_weighted():
    wm = model()
    batch = make_batch()
    torch.manual_seed(3)
    _, m10, _ = wm.loss(batch)
    wm.cfg = dataclasses.replace(TINY, cost_pos_weight=1.0)
    torch.manual_seed(3)
    _, m1, _ = wm.loss(batch)
    assert m10["wm/cost"] > m1["wm/cost"]


def test_observe_and_obs_step_agree():
    wm = model()
    batch = make_batch()
    posts, priors = wm.observe(
        batch["obs"], batch["prev_action"], batch["is_first"], generator=torch.Generator().manual_seed(7)
    )
    g = torch.Generator().manual_seed(7)
    state = wm.initial_state(B)
    for t in range(T):
        post, prior = wm.obs_step(
            state, batch["prev_action"][:, t], batch["obs"][:, t], batch["is_first"][:, t], generator=g
        )
        for key in post:
            torch.testing.assert_close(post[key], posts[key][:, t], rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(prior[key], priors[key][:, t], rtol=1e-5, atol=1e-5)
        state = post


def test_is_first_resets_the_state():
    wm = model()
    batch = make_batch()
    posts, _ = wm.observe(batch["obs"], batch["prev_action"], batch["is_first"])
    # sequence 0 restarts at t = 4: its deter there equals a fresh start on the same observation
    fresh, _ = wm.observe(batch["obs"][:1, 4:], batch["prev_action"][:1, 4:], batch["is_first"][:1, 4:])
    torch.testing.assert_close(posts["deter"][0, 4], fresh["deter"][0, 0])


def test_same_generator_same_imagination():
    wm = model()
    s = wm.initial_state(4)
    a = torch.rand(4, 10, A) * 2 - 1
    r1 = wm.rollout(s, a, torch.Generator().manual_seed(3))
    r2 = wm.rollout(s, a, torch.Generator().manual_seed(3))
    torch.testing.assert_close(r1["stoch"], r2["stoch"])
    m1, m2 = wm.rollout(s, a, sample=False), wm.rollout(s, a, sample=False)
    torch.testing.assert_close(m1["deter"], m2["deter"])


def test_config_is_strict():
    with pytest.raises(ConfigError, match="deter"):
        from_mapping(WorldModelConfig, {"detr": 64})
    with pytest.raises(ConfigError, match="bins"):
        from_mapping(WorldModelConfig, {"bins": 64})
    with pytest.raises(ConfigError, match="free_nats"):
        from_mapping(WorldModelConfig, {"free_nats": -1.0})


def _synthetic_dataset(n_seq, t, seed):
    """Linear dynamics in a 30-dim obs, reward and cost functions of the obs, episodes ending."""
    g = torch.Generator().manual_seed(seed)
    mix = torch.randn(D, D, generator=g) * 0.15
    act = torch.randn(A, D, generator=g) * 0.3
    obs = torch.zeros(n_seq, t, D)
    prev_a = torch.zeros(n_seq, t, A)
    x = torch.rand(n_seq, D, generator=g) - 0.5
    for i in range(t):
        a = torch.rand(n_seq, A, generator=g) * 2 - 1
        obs[:, i] = x
        if i + 1 < t:
            prev_a[:, i + 1] = a
        x = torch.tanh(x @ mix + a @ act)
    reward = obs[..., 0] + 0.5 * obs[..., 1]
    cost = torch.where(obs[..., 2] > 0.3, 5.0, 0.0) + obs[..., 3].abs()
    is_first = torch.zeros(n_seq, t, dtype=torch.bool)
    is_first[:, 0] = True
    cont = torch.ones(n_seq, t)
    return {
        "obs": obs,
        "prev_action": prev_a,
        "reward": reward,
        "cost": cost,
        "cont": cont,
        "is_first": is_first,
    }


def test_training_reduces_the_loss():
    torch.manual_seed(0)
    cfg = dataclasses.replace(TINY, deter=32, hidden=32, head_hidden=32, lr=3e-3)
    wm = RSSMWorldModel(cfg)
    data = _synthetic_dataset(32, 12, seed=0)
    opt = torch.optim.Adam(wm.parameters(), lr=cfg.lr)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        first, m0, _ = wm.loss(data)
    for _ in range(100):  # about 5 s on one loaded CPU thread
        idx = torch.randint(0, 32, (8,), generator=g)
        loss, _, _ = wm.loss({k: v[idx] for k, v in data.items()})
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        last, m1, _ = wm.loss(data)
    assert last.item() < 0.5 * first.item()
    for term in ("recon", "reward", "cost"):
        assert m1[f"wm/{term}"] < 0.5 * m0[f"wm/{term}"], term


def test_twohot_round_trip_and_expectation():
    from wmrmoe_ray.core.networks import TwoHot

    cost = TwoHot(63, max_value=100.0, scale=1e-3, nonneg=True)
    y = torch.tensor([0.0, 2e-4, 3e-3, 0.05, 0.7, 5.2, 80.0])
    target = cost.encode(y)
    torch.testing.assert_close(target.sum(-1), torch.ones(7))
    assert (target >= 0).all() and ((target > 0).sum(-1) <= 2).all()
    # a perfectly learned two-hot gives back the target (to the grid's interpolation error)
    back = cost.mean(torch.log(target + 1e-30))
    torch.testing.assert_close(back, y, rtol=0.03, atol=2e-5)
    # the mean is the plain expectation: a 10 % chance of 5.0 and 90 % of ~0 is about 0.5
    mix = 0.1 * cost.encode(torch.tensor(5.0)) + 0.9 * cost.encode(torch.tensor(0.0))
    assert cost.mean(torch.log(mix)).item() == pytest.approx(0.5, rel=0.03)
    reward = TwoHot(63, max_value=100.0)
    r = torch.tensor([-1.5, -0.2, 0.0, 0.4, 1.0])
    torch.testing.assert_close(reward.mean(torch.log(reward.encode(r) + 1e-30)), r, rtol=0.03, atol=0.02)


def test_cost_unweighting_recovers_the_expected_cost():
    """Fit a free cost distribution with the x10 loss weight on c >= 1; predict() must undo it."""
    torch.manual_seed(0)
    cfg = dataclasses.replace(TINY, cost_pos_weight=10.0)
    wm = RSSMWorldModel(cfg)
    bins = wm.cost_bins
    y = torch.where(torch.arange(4000) < 400, 5.0, 0.002)  # 10 % collisions: E[c] = 0.5018
    w = torch.where(y >= cfg.cost_pos_threshold, cfg.cost_pos_weight, 1.0)
    logits = torch.zeros(bins.bins, requires_grad=True)
    opt = torch.optim.Adam([logits], lr=0.1)
    # one shared distribution for every sample: the weighted CE mean is CE against the mean target
    target = (w[:, None] * bins.encode(y)).mean(0)
    for _ in range(300):
        loss = -(target * torch.log_softmax(logits, -1)).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        raw = bins.mean(logits).item()
        calibrated = bins.mean(logits, wm._cost_shift).item()
    assert raw == pytest.approx(10 * 0.1 * 5 / (10 * 0.1 + 0.9), rel=0.05)  # the weighted mean, ~2.6
    assert calibrated == pytest.approx(0.5018, rel=0.05)
    off = RSSMWorldModel(dataclasses.replace(cfg, cost_unweight=False))
    assert off._cost_shift is None


def test_termination_cost_floors_the_cost_read_out_by_the_continuation_head():
    """max(c_hat, termination_cost (1 - cont_hat)) where it is on; the cost head alone where off."""
    feat = torch.randn(64, TINY.feat_dim, generator=torch.Generator().manual_seed(1))
    base, floored = model(), model(cfg=dataclasses.replace(TINY, termination_cost=5.0))
    floored.load_state_dict(base.state_dict())
    with torch.no_grad():
        cost = base.predict(feat).cost
    cont = torch.linspace(0.0, 1.0, 64)  # cover the whole range of the head
    low = floored.floored_cost(cost, cont)
    torch.testing.assert_close(low, torch.maximum(cost, 5.0 * (1.0 - cont)))
    assert (low > cost).any() and (low == cost).any()  # the floor binds on some rows only
    torch.testing.assert_close(base.floored_cost(cost, cont), cost)  # off: unchanged
    with pytest.raises(ConfigError, match="termination_cost"):
        dataclasses.replace(TINY, termination_cost=-1.0).validate()


# -- open-loop head loss (world_model.open_loop_*) --------------------------------------------------
OPEN = dataclasses.replace(TINY, seq_len=20, open_loop_horizon=5, open_loop_stride=4)


def _open_batch():
    # T = 20, K = 5, stride 4: starts 0, 4, 8, 12; windows t+1..t+5 = 1-5, 5-9, 9-13, 13-17
    batch = make_batch(b=2, t=20, seed=3)
    batch["is_first"][:] = False
    batch["is_first"][:, 0] = True
    batch["is_first"][0, 6] = True  # sequence 0: a new episode at 6
    return batch


def test_open_loop_loss_is_off_by_default_and_adds_its_weighted_term():
    batch = _open_batch()
    wm = model(cfg=OPEN)
    wm.cfg = TINY
    torch.manual_seed(1)
    off, m_off, _ = wm.loss(batch)
    assert "wm/open_loop" not in m_off
    wm.cfg = dataclasses.replace(OPEN, open_loop_weight=0.5)
    torch.manual_seed(1)
    on, m_on, _ = wm.loss(batch)
    assert m_on["wm/open_loop"] > 0
    assert (on - off).item() == pytest.approx(0.5 * m_on["wm/open_loop"], rel=1e-4)


def test_open_loop_targets_stop_at_the_next_episode():
    batch = _open_batch()
    wm = model(cfg=OPEN)
    with torch.no_grad():  # a confident reward head: a changed target changes its cross-entropy
        wm.reward_head.out.weight.zero_()
        wm.reward_head.out.bias.zero_()
        wm.reward_head.out.bias[OPEN.bins // 2] = 10.0

    def open_loss(b):
        torch.manual_seed(1)
        posts, _ = wm.observe(b["obs"], b["prev_action"], b["is_first"])
        torch.manual_seed(2)
        return wm._open_loop_loss(posts, b).item()

    base = open_loss(batch)
    # step 7 of sequence 0 lies only in the window 5-9, after the new episode at 6: not scored
    masked = {k: v.clone() for k, v in batch.items()}
    masked["reward"][0, 7] = 0.0  # the confident bin
    assert open_loss(masked) == pytest.approx(base, rel=1e-6)
    # step 5 lies in windows 1-5 and 5-9, before that episode start: scored
    scored = {k: v.clone() for k, v in batch.items()}
    scored["reward"][0, 5] = 0.0
    assert open_loss(scored) < base - 1e-2
    # the same step in sequence 1 (no episode start there) is scored too
    other = {k: v.clone() for k, v in batch.items()}
    other["reward"][1, 7] = 0.0
    assert open_loss(other) < base - 1e-2


def test_open_loop_loss_trains_the_prior_and_not_the_decoder():
    batch = _open_batch()
    wm = model(cfg=OPEN)
    posts, _ = wm.observe(batch["obs"], batch["prev_action"], batch["is_first"])
    wm._open_loop_loss(posts, batch).backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in wm.prior_net.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in wm.cost_head.parameters())
    assert all(p.grad is None or p.grad.abs().max() == 0 for p in wm.decoder.parameters())


def test_open_loop_horizon_is_checked_against_the_sequence():
    with pytest.raises(ConfigError, match="open_loop_horizon"):
        from_mapping(WorldModelConfig, {"seq_len": 8, "open_loop_horizon": 8})


def test_physical_obs_units_symlog_metres_and_decode_back_to_normalised_features():
    """obs_units="physical": the encoder reads and the decoder predicts symlog of each feature
    times its layout scale (a 10 m gap and a 20 m one differ by ~0.65 there, by ~0.1 normalised);
    decode() returns normalised features again; the weights are the same as normalised's."""
    from wmrmoe_ray.core.layout import DEFAULT_LAYOUT
    from wmrmoe_ray.core.networks import symlog

    phys = model(0, dataclasses.replace(TINY, obs_units="physical"))
    norm = model(0)
    assert phys.state_dict().keys() == norm.state_dict().keys()
    scale = torch.tensor(DEFAULT_LAYOUT.offsets_scales()[1], dtype=torch.float32)
    scale[0] = 1.0  # the ego's progress stays normalised
    obs = make_batch()["obs"]
    assert torch.allclose(phys.obs_target(obs), symlog(obs * scale))
    assert torch.equal(norm.obs_target(obs), symlog(obs))
    gap = torch.zeros(2, D)
    gap[:, 6] = torch.tensor([10.0, 20.0]) / scale[6]  # the nearest neighbour's dx
    d_phys, d_norm = (m.obs_target(gap)[:, 6] for m in (phys, norm))
    assert float(d_phys[1] - d_phys[0]) > 0.6 > 0.12 > float(d_norm[1] - d_norm[0])
    # the decoder's output maps back to the normalised features, inside [-1, 1]
    with torch.no_grad():
        phys.decoder.out.weight.zero_()
        phys.decoder.out.bias.copy_(symlog(obs[0, 0] * scale))
        dec = phys.decode(torch.zeros(1, phys.feat_dim))
    assert torch.allclose(dec[0], obs[0, 0], atol=1e-5)
    # and the loss trains on the new targets
    loss, metrics, _ = phys.loss(make_batch())
    assert torch.isfinite(loss) and metrics["wm/recon"] > 0


def test_obs_units_are_checked():
    with pytest.raises(ConfigError, match="obs_units='metres'"):
        dataclasses.replace(TINY, obs_units="metres").validate()
    with pytest.raises(ConfigError, match="obs_dim 12"):
        dataclasses.replace(TINY, obs_units="physical", obs_dim=12).validate()
