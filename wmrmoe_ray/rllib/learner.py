"""The TorchLearner: optimizers of all parts, core losses, EMA and lambda after each update.

No math here: the world model's ELBO (``RSSMWorldModel.loss``), the critic and actor losses of the
long-term expert (``LongTermExpert``), the router distillation (``router.gate_loss``) and the dual
step on lambda (``Lagrange.update``) are all core functions. Each loss only reaches its own
parameters (the actor loss gives zero gradient to the world model, a core test proves it), so one
backward pass of their sum feeds four optimizers.

Per update the learner's own work is kept to few tensor operations: fused Adam steps, the gradient
clip's norms and scaling over all of an optimizer's gradients at once, and no second per-parameter
finiteness check where the clip's norms already show every gradient finite.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from ray.rllib.core.learner.torch.torch_learner import TorchLearner
from ray.rllib.utils.metrics import NUM_ENV_STEPS_SAMPLED_LIFETIME

from wmrmoe_ray.core.lagrange import Lagrange
from wmrmoe_ray.core.router import gate_loss

OPTIMIZERS = ("world_model", "actor", "critic", "router")


class NonFiniteLossError(RuntimeError):
    """``training.max_nonfinite_updates`` learner updates in a row had a non-finite loss."""


class WMRMoETorchLearner(TorchLearner):
    def build(self) -> None:
        threads = getattr(self.config, "learner_threads", None)
        if threads is not None:  # process-wide: with num_learners=0 the learner is the driver
            torch.set_num_threads(threads)
        super().build()
        self._lagrange: dict[str, Lagrange] = {}
        self._cost_estimate: dict[str, float] = {}
        self._updates = 0
        self._env_steps = 0  # from the last update's timesteps (router_start_steps)
        self._finite: dict[str, bool] = {}  # module id -> this update's clip norms were all finite
        self._skipped: dict[str, bool] = {}  # module id -> this update's loss was not finite (skipped)
        self._nonfinite_run = 0  # updates in a row with a skipped module

    def _lag(self, module_id: str) -> Lagrange:
        if module_id not in self._lagrange:
            mod = self.module[module_id].unwrapped()
            lag = Lagrange(mod.method_cfg.lagrange)
            lag.load_state_dict({"value": float(mod.lagrange_lambda), "updates": int(mod.lagrange_updates)})
            self._lagrange[module_id] = lag
        return self._lagrange[module_id]

    def configure_optimizers_for_module(self, module_id: str, config: Any = None) -> None:
        mod = self.module[module_id].unwrapped()
        cfg = mod.method_cfg
        groups = {
            "world_model": (list(mod.world_model.parameters()), cfg.world_model.lr, cfg.world_model.eps),
            "actor": (mod.expert.actor_parameters(), cfg.expert.actor_lr, cfg.expert.eps),
            "critic": (mod.expert.critic_parameters(), cfg.expert.critic_lr, cfg.expert.eps),
            "router": (list(mod.router.parameters()), cfg.router.lr, 1e-8),
        }
        for name, (params, lr, eps) in groups.items():
            self.register_optimizer(
                module_id=module_id,
                optimizer_name=name,
                optimizer=_adam(params, lr, eps),
                params=params,
                lr_or_lr_schedule=lr,
            )

    def postprocess_gradients_for_module(
        self, *, module_id: str, config: Any = None, module_gradients_dict: dict
    ) -> dict:
        cfg = self.module[module_id].unwrapped().method_cfg
        clip = {
            "world_model": cfg.world_model.grad_clip,
            "actor": cfg.expert.grad_clip,
            "critic": cfg.expert.grad_clip,
            "router": cfg.router.grad_clip,
        }
        finite = True
        for name, optimizer in self.get_optimizers_for_module(module_id=module_id):
            grads = self.filter_param_dict_for_optimizer(module_gradients_dict, optimizer)
            grads = {k: g for k, g in grads.items() if g is not None}
            if grads:
                norm = float(_clip(list(grads.values()), clip[name]))
                finite = finite and math.isfinite(norm)
                self.metrics.log_value((module_id, f"grad_norm/{name}"), norm, window=1)
            module_gradients_dict.update(grads)
        self._finite[module_id] = finite
        return module_gradients_dict

    def apply_gradients(self, gradients_dict: dict) -> None:
        """TorchLearner's step of every optimizer, without its two finiteness checks per parameter
        where the clip's norms were finite for every module (a non-finite gradient makes its norm
        non-finite); otherwise, or with lr schedulers or grad scalers, TorchLearner's own."""
        finite = all(self._finite.get(m, False) for m in self._module_optimizers)
        self._finite = {}
        if not finite or self._lr_scheduler_classes is not None or self._grad_scalers is not None:
            super().apply_gradients(gradients_dict)
            return
        for pid, grad in gradients_dict.items():
            self._params[pid].grad = grad
        for module_id, optimizer_names in self._module_optimizers.items():
            for optimizer_name in optimizer_names:
                self.get_optimizer(module_id, optimizer_name).step()

    def compute_loss_for_module(
        self, *, module_id: str, config: Any = None, batch: dict, fwd_out: dict
    ) -> torch.Tensor:
        mod = self.module[module_id].unwrapped()
        cfg = mod.method_cfg
        wm_batch = {k: batch[k].float() for k in ("obs", "prev_action", "reward", "cost", "cont")}
        wm_batch["is_first"] = batch["is_first"].bool()

        wm_loss, metrics, posts = mod.world_model.loss(wm_batch)

        # Long-term expert on imagined trajectories from every posterior state.
        start = {k: v.reshape(-1, *v.shape[2:]) for k, v in posts.items()}
        n_start = cfg.training.imagine_starts
        imag_start = start
        if 0 < n_start < batch["obs"].shape[0] * batch["obs"].shape[1]:
            pick = torch.randperm(batch["obs"].shape[0] * batch["obs"].shape[1])[:n_start]
            imag_start = {k: v[pick] for k, v in start.items()}
        traj = mod.expert.imagine(mod.world_model, imag_start)
        critic_loss, actor_loss, expert_metrics = mod.expert.losses(traj, mod.lagrange_lambda)
        metrics |= expert_metrics
        if cfg.training.lagrange_source == "episode_starts":
            # J_c(pi) = E_{s_0}[V_c(s_0)]: the cost critic on the replayed episodes' first states
            first = batch["is_first"].reshape(-1).bool()
            if bool(first.any()):
                with torch.no_grad():
                    feat0 = mod.world_model.features({k: v[first] for k, v in start.items()})
                    j_c = float(mod.expert.values(feat0)[1].mean())
                self._cost_estimate[module_id] = j_c
                metrics["critic/cost_value_episode_start"] = j_c
        else:
            self._cost_estimate[module_id] = expert_metrics["critic/cost_value_start"]

        # Router distillation on the replayed steps where the planner acted.
        total = wm_loss + critic_loss + actor_loss
        parts = {"world_model": wm_loss, "critic": critic_loss, "actor": actor_loss}
        planned = batch["trace_planned"].reshape(-1) > 0.5
        if self._env_steps >= cfg.training.router_start_steps and bool(planned.any()):
            feat = mod.world_model.features(start)[planned].detach()
            take = {
                k: batch[f"trace_{k}"].reshape(-1, *batch[f"trace_{k}"].shape[2:])[planned].float()
                for k in ("g_summary", "u_prev", "elite_share", "uncertainty", "advantage")
            }
            router_loss, router_metrics = gate_loss(
                mod.router,
                feat,
                take["g_summary"],
                take["u_prev"],
                take["elite_share"],
                take["uncertainty"],
                take["advantage"],
                enabled=cfg.planner.enabled(),
            )
            total = total + router_loss
            parts["router"] = router_loss
            metrics |= router_metrics
            metrics["router/planned_frac"] = float(planned.float().mean())
        self.metrics.log_dict(metrics, key=module_id, window=1)
        bad = [name for name, value in parts.items() if not bool(torch.isfinite(value.detach()))]
        self._skipped[module_id] = bool(bad)
        # "sum" stats are cleared at each reduce: the count of this iteration's skipped updates
        self.metrics.log_value((module_id, "learner/skipped_updates"), float(bool(bad)), reduce="sum")
        if bad:
            self._check_nonfinite_run(module_id, bad)
            # skip the update: a loss with no path to any parameter leaves every gradient None, so
            # no optimizer moves (and, below, neither the targets nor lambda)
            return torch.zeros((), device=total.device, requires_grad=True)
        return total

    def _check_nonfinite_run(self, module_id: str, bad: list[str]) -> None:
        limit = self.module[module_id].unwrapped().method_cfg.training.max_nonfinite_updates
        if self._nonfinite_run + 1 >= limit:
            raise NonFiniteLossError(
                f"{limit} learner updates in a row had a non-finite loss (this one: {', '.join(bad)}); "
                "each was skipped and training stops here. Lower that part's learning rate (e.g. "
                "world_model.lr, expert.actor_lr), check the env's rewards and costs, or --resume from "
                "the last checkpoint (the skipped updates changed nothing)."
            )

    def after_gradient_based_update(self, *, timesteps: dict[str, Any]) -> None:
        super().after_gradient_based_update(timesteps=timesteps)
        self._updates += 1
        self._env_steps = int(timesteps.get(NUM_ENV_STEPS_SAMPLED_LIFETIME, self._env_steps) or 0)
        skipped = self._skipped
        self._skipped = {}
        self._nonfinite_run = self._nonfinite_run + 1 if any(skipped.values()) else 0
        for module_id in self.module.keys():  # noqa: SIM118 (MultiRLModule iterates differently)
            if skipped.get(module_id, False):
                continue
            mod = self.module[module_id].unwrapped()
            training = mod.method_cfg.training
            if self._updates % training.target_every == 0:
                mod.expert.update_targets()
            if self._updates % training.lagrange_every == 0:
                if training.lagrange_source == "episodes":
                    estimate = timesteps.get("episode_discounted_cost_mean")
                else:
                    estimate = self._cost_estimate.get(module_id)
                if estimate is not None:
                    lag = self._lag(module_id)
                    self.metrics.log_dict(lag.update(float(estimate)), key=module_id, window=1)
                    mod.lagrange_lambda.fill_(lag.value)
                    mod.lagrange_updates.fill_(lag.updates)


def _adam(params: list[torch.nn.Parameter], lr: float, eps: float) -> torch.optim.Adam:
    """Adam with its fused kernel (one operation per step, not several per parameter) where the
    parameters' device has one; the same update rule as the default implementation."""
    try:
        return torch.optim.Adam(params, lr=lr, eps=eps, fused=True)
    except RuntimeError:
        return torch.optim.Adam(params, lr=lr, eps=eps, foreach=True)


def _clip(grads: list[torch.Tensor], max_norm: float) -> torch.Tensor:
    """Scale ``grads`` in place to a global 2-norm of at most ``max_norm``; returns the norm before."""
    norm = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))
    scale = (max_norm / (norm + 1e-6)).clamp(max=1.0)
    torch._foreach_mul_(grads, scale)
    return norm
