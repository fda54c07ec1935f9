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

    L = w_o |dec(feat) - symlog(s o)|^2 + w_r CE_twohot(r) + w_c u(c) CE_twohot(c) + w_cont BCE(cont)
        + beta_dyn max(F, KL[sg(q) || p]) + beta_rep max(F, KL[q || sg(p)])

with ``s = 1`` (``obs_units = "normalised"``) or the layout's per-feature scales (``"physical"``:
centred metres and m/s, so that symlog resolves a 10 m gap from a 20 m one as DreamerV3's symlog
of raw vectors does; the encoder reads the same ``symlog(s o)``), free bits ``F``
(``free_nats``), KL balancing (``beta_dyn``, ``beta_rep``), unimix on both prior and posterior,
and ``u(c) = cost_pos_weight`` where ``c >= cost_pos_threshold`` (SafeDreamer up-weights
positive-cost steps x10), else 1; ``predict`` divides that weight back out of the learned cost
distribution (``cost_unweight``), so its expected cost stays calibrated. The paper's single
``beta`` is split DreamerV3's way.

Reward and cost heads are two-hot regressions (:class:`wmrmoe_ray.core.networks.TwoHot`); the cost
grid is uniform in ``symlog(c / cost_scale)`` so that the small risk-field costs are resolved, and
``predict`` returns plain expectations in env units (docs/WORLD_MODEL.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from torch.nn import functional as F

from wmrmoe_ray.core.layout import ACTION_DIM, DEFAULT_LAYOUT
from wmrmoe_ray.core.networks import (
    MLP,
    TwoHot,
    mode_onehot,
    sample_onehot,
    symexp,
    symlog,
    unimix_logits,
)
from wmrmoe_ray.core.protocols import Prediction, State
from wmrmoe_ray.core.strict_config import ConfigError, check_range

OBS_UNITS = ("normalised", "physical")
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
    # the cost read-out's floor from the continuation head: max(c_hat, termination_cost (1 - cont_hat)).
    # Every termination of the CMDP (a collision or a road departure) costs 5, so a step's expected
    # cost is at least 5 P(it ends the episode); 0 = off (the cost head alone). docs/WORLD_MODEL.md
    termination_cost: float = 0.0
    lr: float = 3e-4  # Adam learning rate (DreamerV3: 1e-4 at large sizes; small models take more)
    eps: float = 1e-8  # Adam epsilon
    grad_clip: float = 100.0  # global gradient-norm clip
    batch_size: int = 16  # B sequences per update
    seq_len: int = 64  # T steps per sequence
    # open-loop head loss (PlaNet's overshooting for the heads; off = 0, the paper's loss): from
    # posterior states every ``open_loop_stride`` steps, ``open_loop_horizon`` prior steps under the
    # real actions, the reward, cost and continuation losses on those imagined states, x weight
    open_loop_horizon: int = 0  # K
    open_loop_stride: int = 4
    open_loop_weight: float = 1.0
    # the units the encoder reads and the decoder predicts, under symlog: "normalised" (the env's
    # [-1, 1] features, today's), or "physical" (each feature times its layout scale: metres, m/s;
    # DreamerV3 symlogs the raw vector so that small gaps are resolved; docs/WORLD_MODEL.md)
    obs_units: str = "normalised"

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
        check_range("world_model.termination_cost", self.termination_cost, 0.0, self.cost_max)
        check_range("world_model.lr", self.lr, 0.0, 1.0, lo_open=True)
        check_range("world_model.eps", self.eps, 0.0, lo_open=True)
        check_range("world_model.grad_clip", self.grad_clip, 0.0, lo_open=True)
        check_range("world_model.batch_size", self.batch_size, 1)
        check_range("world_model.seq_len", self.seq_len, 2)
        check_range("world_model.open_loop_horizon", self.open_loop_horizon, 0, self.seq_len - 1)
        check_range("world_model.open_loop_stride", self.open_loop_stride, 1)
        check_range("world_model.open_loop_weight", self.open_loop_weight, 0.0)
        if self.obs_units not in OBS_UNITS:
            raise ConfigError(
                f"world_model.obs_units={self.obs_units!r}: choose one of {', '.join(map(repr, OBS_UNITS))}."
            )
        if self.obs_units == "physical" and self.obs_dim != DEFAULT_LAYOUT.obs_dim:
            raise ConfigError(
                f"world_model.obs_units='physical' needs the layout's observation (obs_dim "
                f"{DEFAULT_LAYOUT.obs_dim}), not obs_dim {self.obs_dim}; use obs_units='normalised'."
            )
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


def physical_scales() -> list[float]:
    """Per-feature factors of ``obs_units = "physical"``: the layout's scales (normalised feature x
    scale = centred metres, m/s), except the ego's progress ``x``, which stays normalised: centred
    on 500 m, symlog would ask for metre precision of a feature no dynamics depends on."""
    scales = [float(v) for v in DEFAULT_LAYOUT.offsets_scales()[1]]
    scales[0] = 1.0
    return scales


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
        # obs_units="physical": normalised features times their scales before symlog (not saved)
        units = torch.tensor(physical_scales(), dtype=torch.float32)
        self.register_buffer("_obs_scale", units if cfg.obs_units == "physical" else None, persistent=False)
        self._obs_scale: torch.Tensor | None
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

    def imagine_stepper(
        self, generator: torch.Generator | None = None, sample: bool = True
    ) -> Callable[[State, torch.Tensor], State]:
        """``(state, action) -> state``: :meth:`img_step` for imagination in training.

        The same transition with the same draws from ``generator``, computed the way
        :meth:`observe` computes its steps (the class drawn from the unimix probabilities, the
        GRU's gates with one ``lerp``, the layers called as functions); the state holds ``deter``
        and ``stoch`` only (the prior's log-probabilities are left out: imagination reads none).
        Tensors derived from the parameters are taken when the stepper is made: make it where the
        parameters are as the steps should see them (e.g. inside ``frozen``).
        """
        cell = _Cell(self)

        def step(state: State, action: torch.Tensor) -> State:
            deter = cell.gru(cell.img_in(state["stoch"].flatten(-2), action), state["deter"])
            probs = cell.probs(cell.prior(deter))
            if sample:
                shape = (*probs.shape[:-1], 1)
                u = torch.rand(shape, generator=generator, device=probs.device, dtype=probs.dtype)
                idx = _cdf_index(probs, u)
            else:
                idx = probs.argmax(-1, keepdim=True)
            return {"deter": deter, "stoch": _onehot_st(probs, idx)}

        return step

    def predict(self, feat: torch.Tensor) -> Prediction:
        return self._prediction(
            self.reward_head(feat), self.cost_head(feat), self.cont_head(feat).squeeze(-1)
        )

    def _prediction(
        self, reward_logits: torch.Tensor, cost_logits: torch.Tensor, cont_logit: torch.Tensor
    ) -> Prediction:
        """:meth:`predict` from the heads' outputs (the loss reuses those of its own head calls)."""
        reward = self.reward_bins.mean(reward_logits)
        cost = self.cost_bins.mean(cost_logits, self._cost_shift)
        cont = torch.sigmoid(cont_logit)
        return Prediction(reward=reward, cost=self.floored_cost(cost, cont), cont=cont)

    def floored_cost(self, cost: torch.Tensor, cont: torch.Tensor) -> torch.Tensor:
        """The cost head's expectation with ``termination_cost``'s floor (identity when it is 0):
        ``max(c_hat, termination_cost * (1 - cont_hat))``. Packed planning steps apply it too."""
        tc = self.cfg.termination_cost
        return cost if tc <= 0.0 else torch.maximum(cost, tc * (1.0 - cont))

    def decode(self, feat: torch.Tensor) -> torch.Tensor:
        out = symexp(self.decoder(feat))
        return (out if self._obs_scale is None else out / self._obs_scale).clamp(-1.0, 1.0)

    def obs_target(self, obs: torch.Tensor) -> torch.Tensor:
        """What the encoder reads and the decoder predicts for normalised observations ``obs``:
        ``symlog(obs)``, or with ``obs_units="physical"`` ``symlog(obs * scale)`` (centred
        metres and m/s, :func:`physical_scales`)."""
        return symlog(obs if self._obs_scale is None else obs * self._obs_scale)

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
        post = self._posterior(prior["deter"], self.encoder(self.obs_target(obs)), generator, sample)
        return post, prior

    def observe(
        self,
        obs: torch.Tensor,
        prev_action: torch.Tensor,
        is_first: torch.Tensor,
        state: State | None = None,
        generator: torch.Generator | None = None,
    ) -> tuple[State, State]:
        """Posteriors and priors ``(B, T, ...)`` along sequences; ``state`` is the one before ``t = 0``.

        Step by step this is :meth:`obs_step` (``sample=True``) with the same uniform numbers drawn
        from ``generator``, rearranged so that the sequential loop holds only the recurrence
        ``(h, z) -> (h', z')``; in exact arithmetic the outputs and their gradients are the same:

        - all steps at once: the encoder, the resets of the previous action, and the halves of the
          image input layer and of the posterior's first layer that read the action and the
          embedding (those layers are linear in the concatenation ``[z, a]`` and ``[h, embed]``);
        - after the loop, on all steps at once: the prior head and the prior's sample (nothing in
          the recurrence reads them), and the log of the posterior's probabilities;
        - one ``torch.rand`` for the uniforms of every sample, in the per-step order (prior, then
          posterior at each step; on the CPU consecutive draws are slices of one larger draw);
        - each posterior class drawn from its unimix probabilities themselves (``obs_step`` takes
          the softmax of their logarithm: the same distribution) and the GRU's gates written with
          one ``lerp`` and the update gate's ``-1`` folded into its normalisation's bias.

        Over 60 lines for this explanation; the body is the three parts above.
        """
        b, t = is_first.shape
        assert obs.shape[:2] == (b, t) and prev_action.shape[:2] == (b, t), (obs.shape, prev_action.shape)
        cfg = self.cfg
        resets = is_first.any(0).tolist()
        init = self.initial_state(b) if state is None or any(resets) else None
        if state is None:
            state = init
        assert state is not None
        embed = self.encoder(self.obs_target(obs))
        action = prev_action * (1.0 - is_first.to(prev_action.dtype))[..., None]  # a_{t-1}, 0 at a reset
        # the input-only halves for all steps, time-major so that step i's slice is contiguous
        cell = _Cell(self)
        img_pre, post_pre = cell.input_parts(action.transpose(0, 1), embed.transpose(0, 1))
        u = torch.rand(
            (t, 2, b, cfg.stoch_groups, 1), generator=generator, device=embed.device, dtype=embed.dtype
        )
        u_post = u[:, 1].unbind(0)
        deter, stoch = state["deter"], state["stoch"]
        deters, stochs, raws, probs_seq = [], [], [], []
        for i in range(t):
            if resets[i]:
                assert init is not None
                m = is_first[:, i, None]
                deter = torch.where(m, init["deter"], deter)
                stoch = torch.where(m[..., None], init["stoch"], stoch)
            deter = cell.gru(cell.img_in_rest(img_pre[i], stoch.flatten(-2)), deter)
            raw = cell.post_rest(post_pre[i], deter)
            probs = cell.probs(raw)
            stoch = _onehot_st(probs, _cdf_index(probs, u_post[i]))
            deters.append(deter)
            stochs.append(stoch)
            raws.append(raw)
            probs_seq.append(probs)
        deter_seq = torch.stack(deters, 1)
        post_logits = self._log_probs(torch.stack(raws, 1), torch.stack(probs_seq, 1))
        prior_raw = cell.prior(deter_seq)
        prior_probs = cell.probs(prior_raw)
        posts = {"deter": deter_seq, "stoch": torch.stack(stochs, 1), "logits": post_logits}
        priors = {
            "deter": deter_seq,
            "stoch": _onehot_st(prior_probs, _cdf_index(prior_probs, u[:, 0].transpose(0, 1))),
            "logits": self._log_probs(prior_raw, prior_probs),
        }
        return posts, priors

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
        recon = (self.decoder(feat) - self.obs_target(obs)).pow(2).sum(-1)
        reward_logits, cost_logits = self.reward_head(feat), self.cost_head(feat)
        cont_logit = self.cont_head(feat).squeeze(-1)
        reward_l = self.reward_bins.loss(reward_logits, reward)
        cost_w = torch.where(cost >= cfg.cost_pos_threshold, cfg.cost_pos_weight, 1.0)
        cost_l = self.cost_bins.loss(cost_logits, cost) * cost_w
        cont_l = F.binary_cross_entropy_with_logits(cont_logit, cont.to(cont_logit.dtype), reduction="none")
        kl_dyn, kl_rep = _balanced_kl(posts["logits"], priors["logits"])
        terms = {
            "recon": (cfg.recon_weight, recon),
            "reward": (cfg.reward_weight, reward_l),
            "cost": (cfg.cost_weight, cost_l),
            "cont": (cfg.cont_weight, cont_l),
            "kl_dyn": (cfg.kl_dyn, kl_dyn.clamp(min=cfg.free_nats)),
            "kl_rep": (cfg.kl_rep, kl_rep.clamp(min=cfg.free_nats)),
        }
        means = {k: v.mean() for k, (_, v) in terms.items()}
        total = sum((w * means[k] for k, (w, _) in terms.items()), torch.zeros((), device=feat.device))
        if cfg.open_loop_horizon > 0 and cfg.open_loop_weight > 0.0 and t > cfg.open_loop_horizon:
            means["open_loop"] = self._open_loop_loss(posts, batch)
            total = total + cfg.open_loop_weight * means["open_loop"]
        with torch.no_grad():
            pred = self._prediction(reward_logits, cost_logits, cont_logit)
            scalars = {f"wm/{k}": v for k, v in means.items()}
            scalars |= {
                "wm/loss": total,
                "wm/kl": kl_dyn.mean(),
                "wm/reward_mae": (pred.reward - reward).abs().mean(),
                "wm/cost_mae": (pred.cost - cost).abs().mean(),
                "wm/cont_acc": ((pred.cont > 0.5) == (cont > 0.5)).float().mean(),
                "wm/post_entropy": _entropy(posts["logits"]).mean(),
                "wm/prior_entropy": _entropy(priors["logits"]).mean(),
            }
            metrics = dict(zip(scalars, torch.stack(list(scalars.values())).tolist(), strict=True))
        return total, metrics, {k: v.detach() for k, v in posts.items()}

    # -- internals -------------------------------------------------------------------------
    def _open_loop_loss(self, posts: State, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Head losses on ``K`` prior steps from posterior states (``open_loop_*``, module docstring).

        Start ``t`` every ``open_loop_stride`` steps with ``t + K < T``; imagined step ``k``
        (``s_{t+k+1}`` under the real ``a_{t+k}`` = ``prev_action[:, t+k+1]``) is scored against
        the targets received on arriving at ``o_{t+k+1}``, until the next episode starts (an
        ``is_first`` at or before ``t+k+1`` masks it); the episode's last step (a collision's cost,
        ``cont = 0``) is scored. Gradients reach the heads, the prior and the start posteriors.
        """
        cfg = self.cfg
        K = cfg.open_loop_horizon
        t = batch["is_first"].shape[1]
        ts = torch.arange(0, t - K, cfg.open_loop_stride, device=batch["is_first"].device)
        idx = ts[:, None] + 1 + torch.arange(K, device=ts.device)  # (S, K): t + k + 1
        state = {"deter": posts["deter"][:, ts].flatten(0, 1), "stoch": posts["stoch"][:, ts].flatten(0, 1)}
        actions = batch["prev_action"][:, idx].flatten(0, 1)  # (B S, K, A)
        first = batch["is_first"][:, idx].flatten(0, 1).to(actions.dtype)
        valid = torch.cumprod(1.0 - first, -1)  # (B S, K): still the start's episode
        step = self.imagine_stepper(sample=True)
        feats = []
        for k in range(K):
            state = step(state, actions[:, k])
            feats.append(self.features(state))
        feat = torch.stack(feats, 1)  # (B S, K, F)
        reward = batch["reward"][:, idx].flatten(0, 1)
        cost = batch["cost"][:, idx].flatten(0, 1)
        cont = batch["cont"][:, idx].flatten(0, 1)
        cost_w = torch.where(cost >= cfg.cost_pos_threshold, cfg.cost_pos_weight, 1.0)
        cont_logit = self.cont_head(feat).squeeze(-1)
        per_step = (
            cfg.reward_weight * self.reward_bins.loss(self.reward_head(feat), reward)
            + cfg.cost_weight * self.cost_bins.loss(self.cost_head(feat), cost) * cost_w
            + cfg.cont_weight
            * F.binary_cross_entropy_with_logits(cont_logit, cont.to(cont_logit.dtype), reduction="none")
        )
        return (per_step * valid).sum() / valid.sum().clamp(min=1.0)

    def _logits(self, flat: torch.Tensor) -> torch.Tensor:
        shaped = flat.reshape(*flat.shape[:-1], self.cfg.stoch_groups, self.cfg.stoch_classes)
        return unimix_logits(shaped, self.cfg.unimix)

    def _log_probs(self, raw: torch.Tensor, probs: torch.Tensor) -> torch.Tensor:
        """:meth:`_logits` of ``raw`` given its probabilities ``probs`` (their log, or ``log_softmax``
        without unimix, where a probability can underflow to 0)."""
        return torch.log(probs) if self.cfg.unimix > 0 else torch.log_softmax(raw, dim=-1)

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


class _Cell:
    """The RSSM's per-step layers for the sequential loops of training (:meth:`RSSMWorldModel.observe`,
    :meth:`RSSMWorldModel.imagine_stepper`), as functions of the model's tensors.

    The same layers as ``img_in``, ``gru``, ``prior_net`` and ``post_net`` with fewer operations
    per step: the layers called as functions; the GRU's update-gate ``-1`` folded into the bias of
    its normalisation and its output as one ``lerp``; unimix as one ``lerp``; and the linear layers
    on ``[z, a]`` and ``[h, embed]`` split into the columns of the state (per step) and those of the
    inputs (:meth:`input_parts`, all steps at once). In exact arithmetic every output equals the
    modules'; tensors derived from the parameters are taken when the cell is made.
    """

    def __init__(self, wm: RSSMWorldModel) -> None:
        cfg = wm.cfg
        s_dim, d = cfg.stoch_dim, cfg.deter
        self.shape = (cfg.stoch_groups, cfg.stoch_classes)
        self.unimix = cfg.unimix
        self.uniform = wm.h0.new_full((), 1.0 / cfg.stoch_classes)
        img_lin, self.img_norm = _linear_norm(wm.img_in)
        post_lin, self.post_norm = _linear_norm(wm.post_net.body)
        prior_lin, self.prior_norm = _linear_norm(wm.prior_net.body)
        self.img_w, self.img_b = img_lin.weight, img_lin.bias
        self.img_w_state = img_lin.weight[:, :s_dim].t()  # (Z, hidden): the z columns
        self.img_w_action = img_lin.weight[:, s_dim:]
        self.post_w_state = post_lin.weight[:, :d].t()  # (deter, hidden): the h columns
        self.post_w_embed, self.post_b = post_lin.weight[:, d:], post_lin.bias
        self.post_out = (wm.post_net.out.weight, wm.post_net.out.bias)
        self.prior_lin = (prior_lin.weight, prior_lin.bias)
        self.prior_out = (wm.prior_net.out.weight, wm.prior_net.out.bias)
        self.gru_w = wm.gru.linear.weight
        norm = wm.gru.norm
        bias = norm.bias - torch.cat([norm.bias.new_zeros(2 * d), norm.bias.new_ones(d)])
        self.gru_norm = (norm.normalized_shape, norm.weight, bias, norm.eps)

    def input_parts(
        self, action: torch.Tensor, embed: torch.Tensor
    ) -> tuple[tuple[torch.Tensor, ...], tuple[torch.Tensor, ...]]:
        """The action and embedding columns (with the biases) of the image input layer and of the
        posterior's first layer, for ``(T, B, ...)`` inputs: ``T`` slices each."""
        img = F.linear(action, self.img_w_action, self.img_b)
        post = F.linear(embed, self.post_w_embed, self.post_b)
        return img.unbind(0), post.unbind(0)

    def img_in(self, stoch_flat: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        x = F.linear(torch.cat([stoch_flat, action], -1), self.img_w, self.img_b)
        return F.silu(F.layer_norm(x, *self.img_norm))

    def img_in_rest(self, action_part: torch.Tensor, stoch_flat: torch.Tensor) -> torch.Tensor:
        """``img_in`` on ``(B, Z)`` given its action part from :meth:`input_parts`."""
        return F.silu(F.layer_norm(torch.addmm(action_part, stoch_flat, self.img_w_state), *self.img_norm))

    def gru(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        parts = F.layer_norm(F.linear(torch.cat([x, h], -1), self.gru_w), *self.gru_norm)
        reset, cand, update = parts.chunk(3, dim=-1)
        return torch.lerp(h, torch.tanh(torch.sigmoid(reset) * cand), torch.sigmoid(update))

    def prior(self, deter: torch.Tensor) -> torch.Tensor:
        """The prior head's raw output ``(..., G, C)``."""
        hid = F.silu(F.layer_norm(F.linear(deter, *self.prior_lin), *self.prior_norm))
        raw = F.linear(hid, *self.prior_out)
        return raw.reshape(*raw.shape[:-1], *self.shape)

    def post_rest(self, embed_part: torch.Tensor, deter: torch.Tensor) -> torch.Tensor:
        """The posterior head's raw output ``(B, G, C)`` given its embedding part from :meth:`input_parts`."""
        hid = F.silu(F.layer_norm(torch.addmm(embed_part, deter, self.post_w_state), *self.post_norm))
        raw = F.linear(hid, *self.post_out)
        return raw.reshape(*raw.shape[:-1], *self.shape)

    def probs(self, raw: torch.Tensor) -> torch.Tensor:
        """The probabilities whose log is ``RSSMWorldModel._logits(raw)``: ``(1 - u) softmax + u / C``."""
        probs = torch.softmax(raw, dim=-1)
        return torch.lerp(probs, self.uniform, self.unimix) if self.unimix > 0 else probs


def _linear_norm(blocks: nn.Module) -> tuple[nn.Linear, tuple[Any, ...]]:
    """The ``Linear`` that opens ``blocks`` (a ``Sequential`` of Linear, LayerNorm, SiLU) and the
    arguments of ``F.layer_norm`` after the input for the ``LayerNorm`` that follows it."""
    lin, norm = blocks[0], blocks[1]  # type: ignore[index]
    assert isinstance(lin, nn.Linear) and isinstance(norm, nn.LayerNorm), (lin, norm)
    return lin, (norm.normalized_shape, norm.weight, norm.bias, norm.eps)


def _cdf_index(probs: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """``(..., 1)`` index of the class whose CDF interval under ``probs (..., C)`` holds ``u (..., 1)``:
    the number of CDF values below ``u`` (as :func:`sample_onehot` counts them), the last class if
    rounding leaves the CDF's end below ``u`` (only the first ``C - 1`` values are searched)."""
    cdf = probs.detach()[..., :-1].cumsum(-1)
    return torch.searchsorted(cdf, u if u.is_contiguous() else u.contiguous())


def _onehot_st(probs: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """One-hot ``(..., C)`` at ``idx (..., 1)``, with the straight-through gradient of ``probs``."""
    sg = probs.detach()
    return probs + torch.zeros_like(sg).scatter_(-1, idx, 1.0).sub_(sg)


def _balanced_kl(post: torch.Tensor, prior: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(KL[sg(q) || p], KL[q || sg(p)])`` summed over the groups, from log-probabilities.

    Equal to ``categorical_kl`` on the two pairs, without its ``log_softmax``: the latents' logits
    are already normalised log-probabilities (after unimix). The gradients with respect to the
    heads' parameters are the same: the renormalisation only changes the gradient with respect to
    the log-probabilities by multiples of the probabilities, which the softmax that made them
    maps to zero.
    """
    q = post.exp()
    q_sg, post_sg, prior_sg = q.detach(), post.detach(), prior.detach()
    kl_dyn = (q_sg * (post_sg - prior)).sum(-1).sum(-1)
    kl_rep = (q * (post - prior_sg)).sum(-1).sum(-1)
    return kl_dyn, kl_rep


def _entropy(logits: torch.Tensor) -> torch.Tensor:
    return -(torch.softmax(logits, -1) * logits).sum(-1).sum(-1)
