"""RSSM world model for the vector observation (paper Sec. II-B, DreamerV3 recipe).

Latent state ``s_t = (h_t, z_t)``: a deterministic GRU state ``h_t`` (``deter``) and a stochastic
latent ``z_t`` of ``G`` categorical groups with ``C`` classes each (one-hot, straight-through).

- sequence model (prior):   ``h_t = f(h_{t-1}, z_{t-1}, a_{t-1})``, ``z_t ~ p(z_t | h_t)``;
- observation encoder (posterior): ``z_t ~ q(z_t | h_t, o_t)``;
- heads on ``feat_t = [h_t, z_t]``: decoder ``o_t``, reward ``r_t``, cost ``c_t``, continuation.

Batch conventions (the RLlib learner fills these; all ``(B, T, ...)``):

- ``obs[:, t]``: ``o_t``, the normalised observation (``layout.obs_dim`` features);
- ``prev_action[:, t]``: ``a_{t-1}``, the action taken *before* arriving at ``o_t`` (zeros at an
  episode start);
- ``reward[:, t]``, ``cost[:, t]``: received on arriving at ``o_t`` (zero at an episode start);
- ``cont[:, t]``: 0 where ``o_t`` is terminal (terminated, not truncated), else 1;
- ``is_first[:, t]``: ``o_t`` is the first observation of an episode (the state is reset there).

Loss (eq. L(theta), DreamerV3 form; per step, averaged over B and T)::

    L = w_o |dec(feat) - symlog(o)|^2 + w_r CE_twohot(r) + w_c u(c) CE_twohot(c) + w_cont BCE(cont)
        + beta_dyn max(F, KL[sg(q) || p]) + beta_rep max(F, KL[q || sg(p)])

with free bits ``F`` (``free_nats``), KL balancing (``beta_dyn``, ``beta_rep``), unimix on both
prior and posterior, and ``u(c) = cost_pos_weight`` where ``c >= cost_pos_threshold`` (SafeDreamer
up-weights positive-cost steps x10), else 1; ``predict`` divides that weight back out of the
learned cost distribution (``cost_unweight``), so its expected cost stays calibrated. The paper's
single ``beta`` is split DreamerV3's way.

Reward and cost heads are two-hot regressions (:class:`wmrmoe_ray.core.networks.TwoHot`); the cost
grid is uniform in ``symlog(c / cost_scale)`` so that the small risk-field costs are resolved, and
``predict`` returns plain expectations in env units (docs/WORLD_MODEL.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from wmrmoe_ray.core.layout import ACTION_DIM, DEFAULT_LAYOUT
from wmrmoe_ray.core.networks import (
    MLP,
    TwoHot,
    categorical_kl,
    mode_onehot,
    sample_onehot,
    symexp,
    symlog,
    unimix_logits,
)
from wmrmoe_ray.core.protocols import Prediction, State
from wmrmoe_ray.core.strict_config import ConfigError, check_range

BATCH_KEYS = ("obs", "prev_action", "reward", "cost", "cont", "is_first")


@dataclass(frozen=True)
class WorldModelConfig:
    """Sizes, loss weights and optimiser settings of the RSSM (DreamerV3 defaults unless noted)."""

    obs_dim: int = DEFAULT_LAYOUT.obs_dim  # D (30: ego + 4 neighbours x 6 features)
    action_dim: int = ACTION_DIM  # A ([a, delta])
    deter: int = 128  # size of the GRU state h_t
    stoch_groups: int = 8  # G categorical groups in z_t (DreamerV3: 32)
    stoch_classes: int = 8  # C classes per group (DreamerV3: 32)
    hidden: int = 128  # width of encoder, decoder, prior/posterior and GRU input layers
    layers: int = 2  # hidden layers of the encoder and decoder MLPs
    head_hidden: int = 128  # width of the reward, cost and continuation heads
    head_layers: int = 1  # hidden layers of those heads (the planner calls them H x N times)
    bins: int = 63  # two-hot bins of the reward and cost heads
    reward_max: float = 100.0  # |reward| the reward bins reach (per-step reward is about [-2, 1])
    cost_max: float = 20.0  # cost the cost bins reach (per step: DRF ~0..3, + 5 per event)
    cost_scale: float = 1e-3  # cost bins are uniform in symlog(c / cost_scale): resolves 1e-4 .. 100
    unimix: float = 0.01  # uniform mixture of the latent categoricals
    free_nats: float = 1.0  # F: free bits, KL below this is not penalised [nats]
    kl_dyn: float = 0.5  # beta_dyn: trains the prior toward the posterior
    kl_rep: float = 0.1  # beta_rep: trains the posterior toward the prior
    recon_weight: float = 1.0  # w_o
    reward_weight: float = 1.0  # w_r
    cost_weight: float = 1.0  # w_c
    cont_weight: float = 1.0  # w_cont
    cost_pos_weight: float = 10.0  # u: cost-loss multiplier on steps with cost >= threshold
    cost_pos_threshold: float = 1.0  # [cost units] SafeDreamer: cost >= 1
    cost_unweight: bool = True  # predict() undoes the up-weighting (calibrated expected cost)
    lr: float = 3e-4  # Adam learning rate (DreamerV3: 1e-4 at large sizes; small models take more)
    eps: float = 1e-8  # Adam epsilon
    grad_clip: float = 100.0  # global gradient-norm clip
    batch_size: int = 16  # B sequences per update
    seq_len: int = 64  # T steps per sequence

    def validate(self) -> None:
        for name in ("obs_dim", "action_dim", "deter", "stoch_groups", "hidden", "head_hidden"):
            check_range(f"world_model.{name}", getattr(self, name), 1)
        check_range("world_model.stoch_classes", self.stoch_classes, 2)
        check_range("world_model.layers", self.layers, 0, 8)
        check_range("world_model.head_layers", self.head_layers, 0, 8)
        check_range("world_model.bins", self.bins, 3, 1023)
        check_range("world_model.reward_max", self.reward_max, 0.0, 1e6, lo_open=True)
        check_range("world_model.cost_max", self.cost_max, 0.0, 1e6, lo_open=True)
        check_range("world_model.cost_scale", self.cost_scale, 0.0, self.cost_max, lo_open=True)
        check_range("world_model.unimix", self.unimix, 0.0, 1.0, hi_open=True)
        check_range("world_model.free_nats", self.free_nats, 0.0)
        for name in (
            "kl_dyn",
            "kl_rep",
            "recon_weight",
            "reward_weight",
            "cost_weight",
            "cont_weight",
            "cost_pos_threshold",
        ):
            check_range(f"world_model.{name}", getattr(self, name), 0.0)
        check_range("world_model.cost_pos_weight", self.cost_pos_weight, 1.0)
        check_range("world_model.lr", self.lr, 0.0, 1.0, lo_open=True)
        check_range("world_model.eps", self.eps, 0.0, lo_open=True)
        check_range("world_model.grad_clip", self.grad_clip, 0.0, lo_open=True)
        check_range("world_model.batch_size", self.batch_size, 1)
        check_range("world_model.seq_len", self.seq_len, 2)
        if self.bins % 2 == 0:
            raise ConfigError(
                f"world_model.bins={self.bins} must be odd so that 0 is a bin centre; use {self.bins + 1}."
            )

    @property
    def stoch_dim(self) -> int:
        return self.stoch_groups * self.stoch_classes

    @property
    def feat_dim(self) -> int:
        return self.deter + self.stoch_dim


class _GRUCell(nn.Module):
    """GRU with a LayerNorm on the gates and an update bias of -1 (DreamerV3's recurrent cell)."""

    def __init__(self, in_dim: int, size: int) -> None:
        super().__init__()
        self.linear = nn.Linear(in_dim + size, 3 * size, bias=False)
        self.norm = nn.LayerNorm(3 * size)

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        parts = self.norm(self.linear(torch.cat([x, h], -1)))
        reset, cand, update = parts.chunk(3, dim=-1)
        reset = torch.sigmoid(reset)
        cand = torch.tanh(reset * cand)
        update = torch.sigmoid(update - 1.0)
        return update * cand + (1.0 - update) * h


class RSSMWorldModel(nn.Module):
    """The RSSM; implements :class:`wmrmoe_ray.core.protocols.LatentDynamics`.

    State tensors: ``deter (..., deter)``, ``stoch (..., G, C)`` one-hot, ``logits (..., G, C)``
    (log-probabilities after unimix).
    """

    def __init__(self, cfg: WorldModelConfig | None = None, device: torch.device | str = "cpu") -> None:
        super().__init__()
        self.cfg = cfg = cfg or WorldModelConfig()
        cfg.validate()
        g, c = cfg.stoch_groups, cfg.stoch_classes
        self.h0 = nn.Parameter(torch.zeros(cfg.deter))
        self.encoder = MLP(cfg.obs_dim, cfg.hidden, cfg.hidden, cfg.layers)
        self.img_in = nn.Sequential(
            nn.Linear(cfg.stoch_dim + cfg.action_dim, cfg.hidden), nn.LayerNorm(cfg.hidden), nn.SiLU()
        )
        self.gru = _GRUCell(cfg.hidden, cfg.deter)
        self.prior_net = MLP(cfg.deter, g * c, cfg.hidden, 1)
        self.post_net = MLP(cfg.deter + cfg.hidden, g * c, cfg.hidden, 1)
        self.decoder = MLP(cfg.feat_dim, cfg.obs_dim, cfg.hidden, cfg.layers)
        self.reward_head = MLP(cfg.feat_dim, cfg.bins, cfg.head_hidden, cfg.head_layers, out_scale=0.1)
        self.cost_head = MLP(cfg.feat_dim, cfg.bins, cfg.head_hidden, cfg.head_layers, out_scale=0.1)
        self.cont_head = MLP(cfg.feat_dim, 1, cfg.head_hidden, cfg.head_layers)
        self.reward_bins = TwoHot(cfg.bins, cfg.reward_max)
        self.cost_bins = TwoHot(cfg.bins, cfg.cost_max, cfg.cost_scale, nonneg=True)
        # Up-weighting the loss of targets >= threshold by u makes the head learn q(b) ~ u(b) p(b):
        # predict() divides u back out so that its expectation is the expected cost itself.
        shift = torch.where(
            self.cost_bins.values >= cfg.cost_pos_threshold, math.log(cfg.cost_pos_weight), 0.0
        )
        self.register_buffer("_cost_shift", shift if cfg.cost_unweight else None, persistent=False)
        self._cost_shift: torch.Tensor | None
        self.to(device)

    # -- protocol --------------------------------------------------------------------------
    @property
    def feat_dim(self) -> int:
        return self.cfg.feat_dim

    @property
    def device(self) -> torch.device:
        return self.h0.device

    def features(self, state: State) -> torch.Tensor:
        stoch = state["stoch"]
        return torch.cat([state["deter"], stoch.reshape(*stoch.shape[:-2], -1)], -1)

    def img_step(
        self,
        state: State,
        action: torch.Tensor,
        generator: torch.Generator | None = None,
        sample: bool = True,
    ) -> State:
        """Prior step ``s_{t+1} ~ p(. | s_t, a_t)`` over any leading shape.

        ``sample=False`` takes the most likely class of each group (deterministic imagination);
        otherwise one sample per group from ``generator`` (the global RNG when None).
        """
        stoch = state["stoch"]
        x = self.img_in(torch.cat([stoch.reshape(*stoch.shape[:-2], -1), action], -1))
        deter = self.gru(x, state["deter"])
        logits = self._logits(self.prior_net(deter))
        return {"deter": deter, "stoch": self._draw(logits, generator, sample), "logits": logits}

    def predict(self, feat: torch.Tensor) -> Prediction:
        reward = self.reward_bins.mean(self.reward_head(feat))
        cost = self.cost_bins.mean(self.cost_head(feat), self._cost_shift)
        cont = torch.sigmoid(self.cont_head(feat).squeeze(-1))
        return Prediction(reward=reward, cost=cost, cont=cont)

    def decode(self, feat: torch.Tensor) -> torch.Tensor:
        return symexp(self.decoder(feat)).clamp(-1.0, 1.0)

    # -- acting and training ---------------------------------------------------------------
    def initial_state(self, batch_size: int) -> State:
        """``(B, ...)`` start state: ``h = tanh(h0)`` (learned), ``z`` = the prior's mode there."""
        deter = torch.tanh(self.h0).expand(batch_size, -1)
        logits = self._logits(self.prior_net(deter))
        return {"deter": deter, "stoch": mode_onehot(logits), "logits": logits}

    def obs_step(
        self,
        state: State,
        prev_action: torch.Tensor,
        obs: torch.Tensor,
        is_first: torch.Tensor,
        generator: torch.Generator | None = None,
        sample: bool = True,
    ) -> tuple[State, State]:
        """One real step: ``(post, prior)`` for ``o_t`` given ``s_{t-1}`` and ``a_{t-1}``, all ``(B, ...)``.

        Where ``is_first`` the previous state and action are replaced by the initial ones.
        """
        state, prev_action = self._reset(state, prev_action, is_first)
        prior = self.img_step(state, prev_action, generator, sample)
        post = self._posterior(prior["deter"], self.encoder(symlog(obs)), generator, sample)
        return post, prior

    def observe(
        self,
        obs: torch.Tensor,
        prev_action: torch.Tensor,
        is_first: torch.Tensor,
        state: State | None = None,
        generator: torch.Generator | None = None,
    ) -> tuple[State, State]:
        """Posteriors and priors ``(B, T, ...)`` along sequences; ``state`` is the one before ``t = 0``."""
        b, t = is_first.shape
        assert obs.shape[:2] == (b, t) and prev_action.shape[:2] == (b, t), (obs.shape, prev_action.shape)
        if state is None:
            state = self.initial_state(b)
        embed = self.encoder(symlog(obs))  # all steps at once: only the recurrence is sequential
        posts: list[State] = []
        priors: list[State] = []
        for i in range(t):
            s, a = self._reset(state, prev_action[:, i], is_first[:, i])
            prior = self.img_step(s, a, generator)
            state = self._posterior(prior["deter"], embed[:, i], generator, True)
            posts.append(state)
            priors.append(prior)
        return _stack(posts), _stack(priors)

    def rollout(
        self,
        state: State,
        actions: torch.Tensor,
        generator: torch.Generator | None = None,
        sample: bool = True,
    ) -> State:
        """Imagine under given actions ``(..., H, A)`` from ``state`` ``(...)``: states ``(..., H, ...)``.

        Entry ``k`` is ``s_{k+1}``, reached by taking ``actions[..., k, :]`` in ``s_k``.
        """
        out: list[State] = []
        for k in range(actions.shape[-2]):
            state = self.img_step(state, actions[..., k, :], generator, sample)
            out.append(state)
        return {key: torch.stack([s[key] for s in out], dim=actions.dim() - 2) for key in out[0]}

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float], State]:
        """ELBO loss on a ``(B, T)`` batch (module docstring); posteriors are returned detached."""
        missing = [k for k in BATCH_KEYS if k not in batch]
        if missing:
            raise KeyError(f"world-model batch lacks {missing}; it needs {list(BATCH_KEYS)}")
        cfg = self.cfg
        is_first = batch["is_first"]
        b, t = is_first.shape
        obs, reward, cost, cont = batch["obs"], batch["reward"], batch["cost"], batch["cont"]
        assert obs.shape == (b, t, cfg.obs_dim), obs.shape
        assert batch["prev_action"].shape == (b, t, cfg.action_dim), batch["prev_action"].shape
        assert reward.shape == cost.shape == cont.shape == (b, t), (reward.shape, cost.shape, cont.shape)

        posts, priors = self.observe(obs, batch["prev_action"], is_first)
        feat = self.features(posts)
        recon = (self.decoder(feat) - symlog(obs)).pow(2).sum(-1)
        reward_l = self.reward_bins.loss(self.reward_head(feat), reward)
        cost_w = torch.where(cost >= cfg.cost_pos_threshold, cfg.cost_pos_weight, 1.0)
        cost_l = self.cost_bins.loss(self.cost_head(feat), cost) * cost_w
        cont_logit = self.cont_head(feat).squeeze(-1)
        cont_l = F.binary_cross_entropy_with_logits(cont_logit, cont.to(cont_logit.dtype), reduction="none")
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
        total = sum((w * v.mean() for w, v in terms.values()), torch.zeros((), device=feat.device))
        with torch.no_grad():
            pred = self.predict(feat)
            metrics = {f"wm/{k}": float(v.mean()) for k, (_, v) in terms.items()}
            metrics |= {
                "wm/loss": float(total.detach()),
                "wm/kl": float(kl_dyn.mean()),
                "wm/reward_mae": float((pred.reward - reward).abs().mean()),
                "wm/cost_mae": float((pred.cost - cost).abs().mean()),
                "wm/cont_acc": float(((pred.cont > 0.5) == (cont > 0.5)).float().mean()),
                "wm/post_entropy": float(_entropy(posts["logits"]).mean()),
                "wm/prior_entropy": float(_entropy(priors["logits"]).mean()),
            }
        return total, metrics, {k: v.detach() for k, v in posts.items()}

    # -- internals -------------------------------------------------------------------------
    def _logits(self, flat: torch.Tensor) -> torch.Tensor:
        shaped = flat.reshape(*flat.shape[:-1], self.cfg.stoch_groups, self.cfg.stoch_classes)
        return unimix_logits(shaped, self.cfg.unimix)

    @staticmethod
    def _draw(logits: torch.Tensor, generator: torch.Generator | None, sample: bool) -> torch.Tensor:
        return sample_onehot(logits, generator) if sample else mode_onehot(logits)

    def _posterior(
        self, deter: torch.Tensor, embed: torch.Tensor, generator: torch.Generator | None, sample: bool
    ) -> State:
        logits = self._logits(self.post_net(torch.cat([deter, embed], -1)))
        return {"deter": deter, "stoch": self._draw(logits, generator, sample), "logits": logits}

    def _reset(
        self, state: State, prev_action: torch.Tensor, is_first: torch.Tensor
    ) -> tuple[State, torch.Tensor]:
        (b,) = is_first.shape
        first = is_first.to(prev_action.dtype)
        if not bool(first.any()):
            return state, prev_action
        init = self.initial_state(b)
        out = {}
        for key, value in state.items():
            m = first.reshape(b, *([1] * (value.dim() - 1)))
            out[key] = value * (1.0 - m) + init[key] * m
        return out, prev_action * (1.0 - first[:, None])


def _stack(states: list[State]) -> State:
    return {k: torch.stack([s[k] for s in states], dim=1) for k in states[0]}


def _entropy(logits: torch.Tensor) -> torch.Tensor:
    return -(torch.softmax(logits, -1) * logits).sum(-1).sum(-1)
