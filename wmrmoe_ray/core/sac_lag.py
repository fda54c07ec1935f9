"""The long-term expert: latent SAC-Lagrangian on imagined trajectories (paper Sec. III-D).

- actor ``pi_phi(a | s)``: tanh-Gaussian on the world model's features (implements
  :class:`wmrmoe_ray.core.protocols.LatentActor`);
- critics ``v^r_psi(s)``, ``v^c_psi(s)`` with slow EMA targets, regressed on lambda-returns over
  imagined trajectories (eq. L_critic);
- actor loss (eq. L_actor), backpropagated through the learned dynamics (reparameterised actions,
  straight-through latents), with ``sg(lambda)`` on the cost value and an entropy bonus ``eta``;
- the multiplier itself lives in :mod:`wmrmoe_ray.core.lagrange` (eq. L_lag); it is passed in.

Imagination (:meth:`LongTermExpert.imagine`) runs the world model with its parameters frozen, so
the actor loss gives exactly zero gradient to the world model (the graph holds them as constants);
the actor loss likewise freezes the critics. Trajectory indexing: ``feat[:, k]`` is ``s_k`` for
``k = 0..H`` (``s_0`` the start state); ``action[:, k]``, ``log_prob[:, k]`` belong to ``s_k``;
``reward/cost/cont[:, k]`` are predicted at ``s_{k+1}`` (received on arriving there).

Decisions where the paper is silent (docs/WORLD_MODEL.md):

- per-step weights ``w_k = gamma^k prod_{j<k} cont_j`` (detached) for the state ``s_k`` an action
  is taken in; the critic loss uses ``prod_{j<k} cont_j`` (states that exist);
- ``actor_objective="value"`` (default, the paper's eq. L_actor):
  ``J = mean_k w_k [cont_k (v^r(s_{k+1}) - sg(lambda) v^c(s_{k+1})) + eta H_k]``, the value of
  a terminal state masked (nothing follows it; the collision cost sits in the value of the state
  before); ``"lambda_return"`` (Dreamer v1): ``J = mean_k w_k [R^r_k - sg(lambda) R^c_k + eta H_k]``
  with lambda-returns differentiable through rewards, costs and values;
- ``H_k = -log pi(a_k | s_k)``, the one-sample SAC estimate of the tanh-Gaussian's entropy.
"""

from __future__ import annotations

import copy
import functools
import inspect
import math
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn
from torch.nn import functional as F

from wmrmoe_ray.core.layout import ACTION_DIM
from wmrmoe_ray.core.networks import MLP
from wmrmoe_ray.core.protocols import LatentDynamics, State
from wmrmoe_ray.core.returns import discount_weights, lambda_return
from wmrmoe_ray.core.strict_config import check_range

_ATANH_EPS = 1e-6


@dataclass(frozen=True)
class ExpertConfig:
    """Long-term expert (latent SAC-Lag) sizes and learning settings."""

    action_dim: int = ACTION_DIM  # A
    hidden: int = 128  # actor width
    layers: int = 2  # actor hidden layers
    critic_hidden: int = 128
    critic_layers: int = 2
    min_std: float = 0.05  # tanh-Gaussian std bounds, pre-squash (DreamerV3: 0.1 .. 1)
    max_std: float = 1.0
    horizon: int = 15  # H of the imagined trajectories (paper: 15)
    gamma: float = 0.99  # reward discount
    gamma_c: float = 0.99  # cost discount (paper: gamma_c in J_c)
    lam: float = 0.95  # lambda of the lambda-returns
    entropy: float = 1e-2  # eta: entropy bonus (reward units per nat)
    actor_objective: Literal["value", "lambda_return"] = "value"
    imagine_sample: bool = True  # sample the latents in imagination (False: their mode)
    actor_lr: float = 1e-4
    critic_lr: float = 3e-4
    eps: float = 1e-6  # Adam epsilon
    grad_clip: float = 100.0
    target_tau: float = 0.02  # EMA fraction per update_targets() call (slow critics)

    def validate(self) -> None:
        for name in ("action_dim", "hidden", "critic_hidden", "horizon"):
            check_range(f"expert.{name}", getattr(self, name), 1)
        check_range("expert.layers", self.layers, 0, 8)
        check_range("expert.critic_layers", self.critic_layers, 0, 8)
        check_range("expert.min_std", self.min_std, 0.0, lo_open=True)
        check_range("expert.max_std", self.max_std, self.min_std, lo_open=True)
        for name in ("gamma", "gamma_c", "lam"):
            check_range(f"expert.{name}", getattr(self, name), 0.0, 1.0)
        check_range("expert.entropy", self.entropy, 0.0)
        for name in ("actor_lr", "critic_lr"):
            check_range(f"expert.{name}", getattr(self, name), 0.0, 1.0, lo_open=True)
        check_range("expert.eps", self.eps, 0.0, lo_open=True)
        check_range("expert.grad_clip", self.grad_clip, 0.0, lo_open=True)
        check_range("expert.target_tau", self.target_tau, 0.0, 1.0, lo_open=True)


@contextmanager
def frozen(*modules: nn.Module) -> Iterator[None]:
    """Parameters of ``modules`` do not require grad inside the block (restored afterwards)."""
    params = [p for m in modules for p in m.parameters() if p.requires_grad]
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in params:
            p.requires_grad_(True)


class TanhGaussianActor(nn.Module):
    """``a = tanh(u)``, ``u ~ N(mu(f), std(f))``; ``std = min + (max - min) sigmoid(x + 2)``."""

    def __init__(self, feat_dim: int, cfg: ExpertConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.net = MLP(feat_dim, 2 * cfg.action_dim, cfg.hidden, cfg.layers, out_scale=0.1)

    def params(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, raw = self.net(feat).chunk(2, dim=-1)
        std = self.cfg.min_std + (self.cfg.max_std - self.cfg.min_std) * torch.sigmoid(raw + 2.0)
        return mean, std

    def rsample(
        self, feat: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised ``(action (..., A), log_prob (...))``."""
        u, mean, std = self._draw(feat, generator)
        return torch.tanh(u), _log_prob_u(u, mean, std)

    def _draw(
        self, feat: torch.Tensor, generator: torch.Generator | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(u, mean, std)`` of :meth:`rsample`'s draw, ``a = tanh(u)``, before the log-probability
        ``_log_prob_u(u, mean, std)`` (which imagination takes for all its steps at once)."""
        mean, std = self.params(feat)
        eps = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
        return mean + std * eps, mean, std

    def sample(self, feat: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        return self.rsample(feat, generator)[0]

    def mode(self, feat: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.params(feat)[0])

    def log_prob(self, feat: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``log pi(a | f)`` of actions in (-1, 1) (clamped inside by 1e-6), ``(...)``."""
        mean, std = self.params(feat)
        u = torch.atanh(action.clamp(-1.0 + _ATANH_EPS, 1.0 - _ATANH_EPS))
        return _log_prob_u(u, mean, std)

    def entropy(
        self, feat: torch.Tensor, samples: int = 16, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """Monte-Carlo estimate ``-E[log pi(a | f)]`` (no closed form after the tanh), ``(...)``."""
        logps = [self.rsample(feat, generator)[1] for _ in range(samples)]
        return -torch.stack(logps).mean(0)


def _log_prob_u(u: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    gauss = -0.5 * ((u - mean) / std) ** 2 - torch.log(std) - 0.5 * math.log(2 * math.pi)
    # log |d tanh(u) / du| = log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), stable for large |u|
    log_det = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
    return (gauss - log_det).sum(-1)


@dataclass
class Trajectory:
    """An imagined trajectory from ``B`` start states over ``H`` steps (see module docstring)."""

    feat: torch.Tensor  # (B, H + 1, F)
    action: torch.Tensor  # (B, H, A)
    log_prob: torch.Tensor  # (B, H)
    reward: torch.Tensor  # (B, H)
    cost: torch.Tensor  # (B, H)
    cont: torch.Tensor  # (B, H)
    std: torch.Tensor | None = None  # (B, H, A) the actor's pre-squash std at s_k (metrics), if known


class LongTermExpert(nn.Module):
    """Actor, reward and cost critics, and their slow targets."""

    def __init__(
        self, feat_dim: int, cfg: ExpertConfig | None = None, device: torch.device | str = "cpu"
    ) -> None:
        super().__init__()
        self.cfg = cfg = cfg or ExpertConfig()
        cfg.validate()
        self.actor = TanhGaussianActor(feat_dim, cfg)
        self.critic_r = MLP(feat_dim, 1, cfg.critic_hidden, cfg.critic_layers)
        self.critic_c = MLP(feat_dim, 1, cfg.critic_hidden, cfg.critic_layers)
        self.target_r = copy.deepcopy(self.critic_r).requires_grad_(False)
        self.target_c = copy.deepcopy(self.critic_c).requires_grad_(False)
        self.to(device)

    # -- LatentActor -----------------------------------------------------------------------
    def sample(self, feat: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        return self.actor.sample(feat, generator)

    def values(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(v^r, v^c)`` of the online critics, ``(...)`` each (the planner's ``critic=`` callable)."""
        return self.critic_r(feat).squeeze(-1), self.critic_c(feat).squeeze(-1)

    def actor_parameters(self) -> list[nn.Parameter]:
        return list(self.actor.parameters())

    def critic_parameters(self) -> list[nn.Parameter]:
        return [*self.critic_r.parameters(), *self.critic_c.parameters()]

    # -- imagination -----------------------------------------------------------------------
    def imagine(
        self,
        world_model: LatentDynamics,
        start_state: State,
        horizon: int | None = None,
        generator: torch.Generator | None = None,
    ) -> Trajectory:
        """Roll the actor out for ``horizon`` steps from ``start_state`` ``(B, ...)`` (detached)."""
        h = self.cfg.horizon if horizon is None else horizon
        state = {k: v.detach() for k, v in start_state.items()}
        modules = [world_model] if isinstance(world_model, nn.Module) else []
        with frozen(*modules):
            step = _img_stepper(world_model, generator, self.cfg.imagine_sample)  # frozen weights
            feats = [world_model.features(state)]
            actions, draws = [], []
            for _ in range(h):
                u, mean, std = self.actor._draw(feats[-1], generator)
                a = torch.tanh(u)
                state = step(state, a)
                feats.append(world_model.features(state))
                actions.append(a)
                draws.append((u, mean, std))
            # the log-probabilities of all draws at once (they are not needed inside the loop)
            u, mean, std = (torch.stack(x, dim=1) for x in zip(*draws, strict=True))
            feat = torch.stack(feats, dim=1)
            nxt = torch.stack(feats[1:], dim=1)  # contiguous, unlike feat[:, 1:]
            # the "value" objective reads the predictions only as detached weights and targets
            with torch.set_grad_enabled(torch.is_grad_enabled() and self.cfg.actor_objective != "value"):
                pred = world_model.predict(nxt)
        return Trajectory(
            feat=feat,
            action=torch.stack(actions, dim=1),
            log_prob=_log_prob_u(u, mean, std),
            reward=pred.reward,
            cost=pred.cost,
            cont=pred.cont,
            std=std.detach(),
        )

    # -- losses ----------------------------------------------------------------------------
    def losses(
        self, traj: Trajectory, lagrange_lambda: float | torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, float]]:
        """``(critic_loss, actor_loss, metrics)``: :meth:`critic_loss` and :meth:`actor_loss` of
        ``traj``, the same values and gradients, with the online critics evaluated once on the
        ``H + 1`` states rather than on ``s_0..s_{H-1}`` for the one and ``s_1..s_H`` for the other
        (:class:`_CriticValues` routes each loss's gradient as the two separate calls do)."""
        if not torch.is_grad_enabled():
            critic, c_metrics = self.critic_loss(traj)
            actor, a_metrics = self.actor_loss(traj, lagrange_lambda)
            return critic, actor, c_metrics | a_metrics
        params = [p for net in (self.critic_r, self.critic_c) for p in net.parameters() if p.requires_grad]
        v_r, v_c, v_r_next, v_c_next = _CriticValues.apply(traj.feat, (self.critic_r, self.critic_c), *params)
        critic, c_metrics = self._critic_loss(traj, v_r, v_c)
        actor, a_metrics = self._actor_loss(traj, lagrange_lambda, v_r_next, v_c_next)
        return critic, actor, c_metrics | a_metrics

    def critic_loss(self, traj: Trajectory) -> tuple[torch.Tensor, dict[str, float]]:
        """eq. L_critic: ``1/2 E_k alive_k [(v^r(s_k) - V^r_k)^2 + (v^c(s_k) - V^c_k)^2]``."""
        cur = _rows(traj.feat.detach()[:, :-1])
        return self._critic_loss(
            traj, _value(self.critic_r, cur, traj.reward), _value(self.critic_c, cur, traj.cost)
        )

    def _critic_loss(
        self, traj: Trajectory, v_r: torch.Tensor, v_c: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """:meth:`critic_loss` given the online critics' values ``(B, H)`` on ``s_0..s_{H-1}``."""
        cfg = self.cfg
        reward, cost, cont = traj.reward.detach(), traj.cost.detach(), traj.cont.detach()
        with torch.no_grad():
            nxt = _rows(traj.feat[:, 1:])
            target_r, target_c = _value(self.target_r, nxt, reward), _value(self.target_c, nxt, cost)
            if cfg.gamma == cfg.gamma_c:  # both returns in one recursion
                stacked = lambda_return(
                    torch.stack([reward, cost]),
                    torch.stack([target_r, target_c]),
                    cont.expand(2, *cont.shape),
                    cfg.gamma,
                    cfg.lam,
                )
                ret_r, ret_c = stacked[0], stacked[1]
            else:
                ret_r = lambda_return(reward, target_r, cont, cfg.gamma, cfg.lam)
                ret_c = lambda_return(cost, target_c, cont, cfg.gamma_c, cfg.lam)
            alive = discount_weights(cont, 1.0)
        err = (v_r - ret_r) ** 2 + (v_c - ret_c) ** 2
        loss = 0.5 * (alive * err).sum() / alive.sum().clamp(min=1.0)
        with torch.no_grad():
            metrics = _floats(
                {
                    "critic/loss": loss,
                    "critic/reward_value": v_r.mean(),
                    "critic/cost_value": v_c.mean(),
                    "critic/reward_return": ret_r.mean(),
                    "critic/cost_return": ret_c.mean(),
                    # E[v^c(s_k)] on the start states: the J_c estimate that eq. L_lag's dual step reads
                    "critic/cost_value_start": v_c[:, 0].mean(),
                }
            )
        return loss, metrics

    def actor_loss(
        self, traj: Trajectory, lagrange_lambda: float | torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """eq. L_actor (module docstring); ``lagrange_lambda`` is used as ``sg(lambda)``."""
        nxt = _rows(traj.feat[:, 1:])
        with frozen(self.critic_r, self.critic_c):
            v_r = _value(self.critic_r, nxt, traj.cont)
            v_c = _value(self.critic_c, nxt, traj.cont)
        return self._actor_loss(traj, lagrange_lambda, v_r, v_c)

    def _actor_loss(
        self,
        traj: Trajectory,
        lagrange_lambda: float | torch.Tensor,
        v_r: torch.Tensor,
        v_c: torch.Tensor,
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """:meth:`actor_loss` given the frozen critics' values ``(B, H)`` on ``s_1..s_H``."""
        cfg = self.cfg
        lam = (
            lagrange_lambda.detach()
            if isinstance(lagrange_lambda, torch.Tensor)
            else torch.tensor(float(lagrange_lambda))
        ).to(traj.feat.device)
        w = discount_weights(traj.cont.detach(), cfg.gamma)  # (B, H) weight of the action at s_k
        ent = -traj.log_prob
        if cfg.actor_objective == "value":
            keep = traj.cont.detach()
            gain_r, gain_c = keep * v_r, keep * v_c
        else:
            gain_r = lambda_return(traj.reward, v_r, traj.cont, cfg.gamma, cfg.lam)
            gain_c = lambda_return(traj.cost, v_c, traj.cont, cfg.gamma_c, cfg.lam)
        objective = w * (gain_r - lam * gain_c + cfg.entropy * ent)
        loss = -objective.sum(-1).mean() / traj.log_prob.shape[1]
        with torch.no_grad():
            std = traj.std if traj.std is not None else self.actor.params(traj.feat[:, :-1])[1]
            metrics = _floats(
                {
                    "actor/loss": loss,
                    "actor/entropy": ent.mean(),
                    "actor/reward_gain": gain_r.mean(),
                    "actor/cost_gain": gain_c.mean(),
                    "actor/std": std.mean(),
                    "actor/lambda": lam.to(loss.dtype),
                    "actor/imag_reward": traj.reward.mean(),
                    "actor/imag_cost": traj.cost.mean(),
                }
            )
        return loss, metrics

    @torch.no_grad()
    def update_targets(self, tau: float | None = None) -> None:
        """Slow critics: ``target <- (1 - tau) target + tau online``."""
        t = self.cfg.target_tau if tau is None else tau
        pairs = ((self.critic_r, self.target_r), (self.critic_c, self.target_c))
        online: list[torch.Tensor] = [p for src, _ in pairs for p in src.parameters()]
        target: list[torch.Tensor] = [q for _, dst in pairs for q in dst.parameters()]
        assert len(online) == len(target)
        torch._foreach_lerp_(target, online, t)  # every parameter in one call
        for src, dst in pairs:
            for b, c in zip(src.buffers(), dst.buffers(), strict=True):
                c.copy_(b)


class _CriticValues(torch.autograd.Function):
    """``(v^r, v^c)`` of the online critics on a trajectory's states ``feat (B, H + 1, F)``, from one
    evaluation on all ``H + 1`` states, returned as the two pairs the losses read:

    - on ``s_0..s_{H-1}``, for the critic loss: gradients reach the critics' parameters only (the
      states enter as constants, as ``critic_loss`` detaches them);
    - on ``s_1..s_H``, for the actor loss: gradients reach the states only (the critics enter as
      constants, as ``actor_loss`` freezes them).

    The backward runs the two gradient passes of the separate evaluations on one saved graph.
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: torch.autograd.function.FunctionCtx,
        feat: torch.Tensor,
        critics: tuple[nn.Module, nn.Module],
        *params: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        with torch.enable_grad():
            x = feat.detach().requires_grad_()
            rows = x.reshape(-1, x.shape[-1])
            v = torch.stack([net(rows).reshape(x.shape[:-1]) for net in critics])  # (2, B, H + 1)
        ctx.graph = (x, v, params)  # type: ignore[attr-defined]
        ctx.set_materialize_grads(False)
        out = v.detach()
        return out[0, :, :-1].clone(), out[1, :, :-1].clone(), out[0, :, 1:].clone(), out[1, :, 1:].clone()

    @staticmethod
    def backward(  # type: ignore[override]
        ctx: torch.autograd.function.FunctionCtx, *grads: torch.Tensor | None
    ) -> tuple[torch.Tensor | None, ...]:
        # the saved graph stays until this node goes (a retained outer graph can run this again)
        x, v, params = ctx.graph  # type: ignore[attr-defined]
        g_r, g_c, g_r_next, g_c_next = grads
        needs = ctx.needs_input_grad  # type: ignore[attr-defined]
        param_grads: tuple[torch.Tensor | None, ...] = (None,) * len(params)
        feat_grad = None
        wants_params = params and any(needs[2:]) and (g_r is not None or g_c is not None)
        wants_feat = needs[0] and (g_r_next is not None or g_c_next is not None)
        if wants_params:
            up = torch.zeros_like(v)
            for i, g in enumerate((g_r, g_c)):
                if g is not None:
                    up[i, :, :-1] = g
            param_grads = torch.autograd.grad(v, params, up, retain_graph=True, allow_unused=True)
        if wants_feat:
            up = torch.zeros_like(v)
            for i, g in enumerate((g_r_next, g_c_next)):
                if g is not None:
                    up[i, :, 1:] = g
            (feat_grad,) = torch.autograd.grad(v, x, up, retain_graph=True)
        return (feat_grad, None, *param_grads)


def _img_stepper(
    wm: LatentDynamics, generator: torch.Generator | None, sample: bool
) -> Callable[[State, torch.Tensor], State]:
    """``img_step(state, action)`` with the generator and sampling mode where the world model takes
    them (its signature is read once per imagination, not once per step), or the world model's own
    ``imagine_stepper(generator, sample)`` where it has one (the RSSM's: the same transition and
    draws, without the state entries imagination does not read)."""
    stepper = getattr(wm, "imagine_stepper", None)
    if stepper is not None:
        return stepper(generator, sample)  # type: ignore[no-any-return]
    params = inspect.signature(wm.img_step).parameters
    if "generator" in params and "sample" in params:
        return functools.partial(wm.img_step, generator=generator, sample=sample)  # type: ignore[call-arg]
    return wm.img_step


def _rows(feat: torch.Tensor) -> torch.Tensor:
    """``(B, H, F)`` features of any strides as contiguous ``(B H, F)`` rows: an MLP on a strided
    slice such as ``feat[:, 1:]`` runs as a batched matmul per row of B, on rows as one matmul."""
    return feat.reshape(-1, feat.shape[-1])


def _value(net: nn.Module, rows: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """A critic on :func:`_rows` output, shaped back like ``like`` ``(B, H)``."""
    return net(rows).reshape(like.shape)


def _floats(scalars: dict[str, torch.Tensor]) -> dict[str, float]:
    """0-d tensors to floats in one conversion (one stack and one ``tolist``, not one sync each)."""
    values = torch.stack([v.detach().reshape(()) for v in scalars.values()]).tolist()
    return dict(zip(scalars, values, strict=True))
