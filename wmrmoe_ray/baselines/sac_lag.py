"""``--algo sac-lag``: SAC-Lagrangian on RLlib's SAC learner (extended, not forked).

On top of :mod:`wmrmoe_ray.baselines.sac`:

- **costs in the batch**: the replay returns each sampled transition's infos
  (:class:`CostPrioritizedEpisodeReplayBuffer`), and a learner connector piece
  (:class:`AddCostsToBatch`) puts the step's ``info["cost"]`` (the env's per-step cost: risk
  field + road departure + collision) into the train batch as ``cost``;
- **a cost critic** ``Q_c(s, a)`` with its target network in the module
  (:class:`SACLagTorchRLModule`), trained by its own optimizer on
  ``c + gamma (1 - terminated) Q_c'(s', a' ~ pi(s'))`` (MSE; the cost is not bounded like a
  reward, so no Huber clipping);
- **the actor loss** ``(alpha log pi - Q_r + lambda Q_c) / (1 + lambda)`` (OmniSafe's SAC-Lag
  scaling), with ``Q_c`` at a fresh reparameterised action of the same policy
  (:class:`SACLagTorchLearner`);
- **lambda** from the real training episodes' mean cost against ``lagrange.cost_limit``, one step
  per training iteration on the driver (:class:`~wmrmoe_ray.baselines.lagrange.PIDLagrange`),
  sent to the learner(s) and saved with the checkpoint.
"""

from __future__ import annotations

from typing import Any

import torch
from ray.rllib.algorithms.sac.sac_learner import ACTION_DIST_INPUTS_NEXT, QF_PREDS, QF_TWIN_PREDS
from ray.rllib.algorithms.sac.torch.default_sac_torch_rl_module import DefaultSACTorchRLModule
from ray.rllib.algorithms.sac.torch.sac_torch_learner import SACTorchLearner
from ray.rllib.connectors.connector_v2 import ConnectorV2
from ray.rllib.connectors.learner import AddNextObservationsFromEpisodesToTrainBatch
from ray.rllib.core.columns import Columns
from ray.rllib.core.learner.utils import make_target_network
from ray.rllib.core.models.base import ENCODER_OUT
from ray.rllib.core.rl_module.rl_module import RLModuleSpec
from ray.rllib.utils.replay_buffers.prioritized_episode_buffer import PrioritizedEpisodeReplayBuffer

from wmrmoe_ray.baselines.config import (
    CVPOBaselineConfig,
    CVPOSettings,
    LagrangeSettings,
    SACLagBaselineConfig,
)
from wmrmoe_ray.baselines.lagrange import PIDLagrange
from wmrmoe_ray.baselines.sac import BaselineSAC, BaselineSACConfig, sac_config
from wmrmoe_ray.core.strict_config import from_mapping

COST = "cost"  # the train batch's column of per-step costs
# RLlib takes an episode buffer by a name holding "EpisodeReplayBuffer" (a dotted path is resolved)
COST_BUFFER = "wmrmoe_ray.baselines.sac_lag.CostPrioritizedEpisodeReplayBuffer"


class CostPrioritizedEpisodeReplayBuffer(PrioritizedEpisodeReplayBuffer):
    """RLlib's prioritized episode replay, returning each transition's infos (its cost)."""

    def sample(self, *args: Any, **kwargs: Any) -> Any:
        kwargs["include_infos"] = True
        return super().sample(*args, **kwargs)


class AddCostsToBatch(ConnectorV2):
    """``batch["cost"]``: the cost of each sampled one-step transition (the info its step returned)."""

    def __call__(self, *, rl_module: Any, batch: dict[str, Any], episodes: Any, **kwargs: Any) -> Any:
        for episode in self.single_agent_episode_iterator(episodes, agents_that_stepped_only=False):
            info = episode.get_infos(-1) or {}
            self.add_batch_item(batch, COST, float(info.get("cost", 0.0)), episode)
        return batch


class SACLagTorchRLModule(DefaultSACTorchRLModule):
    """RLlib's SAC module plus a cost critic ``cf`` (same architecture as a Q network) and its
    target. Inference (the policy) is unchanged."""

    def setup(self) -> None:
        super().setup()
        if not self.inference_only:
            self.cf_encoder = self.catalog.build_qf_encoder(framework=self.framework)
            self.cf = self.catalog.build_qf_head(framework=self.framework)

    def make_target_networks(self) -> None:
        super().make_target_networks()
        self.target_cf_encoder = make_target_network(self.cf_encoder)
        self.target_cf = make_target_network(self.cf)

    def get_non_inference_attributes(self) -> list[str]:
        return [*super().get_non_inference_attributes(), "cf", "cf_encoder", "target_cf", "target_cf_encoder"]

    def get_target_network_pairs(self) -> list[tuple[Any, Any]]:
        return [
            *super().get_target_network_pairs(),
            (self.cf_encoder, self.target_cf_encoder),
            (self.cf, self.target_cf),
        ]

    def _forward_train_continuous(self, batch: dict[str, Any]) -> dict[str, Any]:
        out = super()._forward_train_continuous(batch)
        dist = self.get_train_action_dist_cls()
        obs, next_obs = batch[Columns.OBS], batch[Columns.NEXT_OBS]
        out["qc_pred"] = self._qf_forward_train_helper(
            {Columns.OBS: obs, Columns.ACTIONS: batch[Columns.ACTIONS]}, self.cf_encoder, self.cf
        )
        # Q_c at a fresh reparameterised action: gradients reach the policy, not the cost critic
        action, _ = dist.from_logits(out[Columns.ACTION_DIST_INPUTS]).rsample_and_logp()
        params = [*self.cf.parameters(), *self.cf_encoder.parameters()]
        for p in params:
            p.requires_grad = False
        out["qc_curr"] = self._qf_forward_train_helper(
            {Columns.OBS: obs, Columns.ACTIONS: action}, self.cf_encoder, self.cf
        )
        for p in params:
            p.requires_grad = True
        with torch.no_grad():
            next_action, _ = dist.from_logits(out[ACTION_DIST_INPUTS_NEXT]).sample_and_logp()
            out["qc_target_next"] = self._qf_forward_train_helper(
                {Columns.OBS: next_obs, Columns.ACTIONS: next_action}, self.target_cf_encoder, self.target_cf
            )
        return out


class SACLagTorchLearner(SACTorchLearner):
    """RLlib's SAC learner plus the cost critic's loss and the Lagrangian actor loss."""

    def build(self) -> None:
        super().build()
        self.lagrange_lambda = float(getattr(self.config, "lagrange_init", 0.0))

    def set_lambda(self, value: float) -> None:
        self.lagrange_lambda = float(value)

    def configure_optimizers_for_module(self, module_id: Any, config: Any = None) -> None:
        super().configure_optimizers_for_module(module_id, config)
        module = self._module[module_id]
        params = self.get_parameters(module.cf_encoder) + self.get_parameters(module.cf)
        self.register_optimizer(
            module_id=module_id,
            optimizer_name="cf",
            optimizer=torch.optim.Adam(params, eps=1e-7),
            params=params,
            lr_or_lr_schedule=config.critic_lr,
        )

    def compute_loss_for_module(
        self, *, module_id: Any, config: Any, batch: dict[str, Any], fwd_out: Any
    ) -> Any:
        total = super().compute_loss_for_module(
            module_id=module_id, config=config, batch=batch, fwd_out=fwd_out
        )
        lam = self.lagrange_lambda
        alive = 1.0 - batch[Columns.TERMINATEDS].float()
        target = (batch[COST] + config.gamma * alive * fwd_out["qc_target_next"]).detach()
        cost_loss = torch.mean(batch["weights"] * (fwd_out["qc_pred"] - target) ** 2)
        reward_actor = self._temp_losses[(module_id, "policy_loss")]
        actor = (reward_actor + lam * torch.mean(fwd_out["qc_curr"])) / (1.0 + lam)
        self._temp_losses[(module_id, "policy_loss")] = actor
        self._temp_losses[(module_id, "cf_loss")] = cost_loss
        self.metrics.log_dict(
            {
                "policy_loss": actor,
                "cost_critic_loss": cost_loss,
                "qc_mean": torch.mean(fwd_out["qc_curr"]),
                "cost_mean": torch.mean(batch[COST]),
                "lagrange_lambda": lam,
            },
            key=module_id,
            window=1,
        )
        return total - reward_actor + actor + cost_loss


class BaselineSACLagConfig(BaselineSACConfig):
    def __init__(self, algo_class: type | None = None) -> None:
        super().__init__(algo_class=algo_class or BaselineSACLag)
        self.algo_name = "sac-lag"
        self.replay_type = COST_BUFFER  # sac_config's replay: the transitions' costs come with them
        self.lagrange: dict[str, Any] = {}

    def validate(self) -> None:
        """RLlib's SAC accepts its episode buffers by name only; ours is its prioritized one with the
        infos returned, so it is validated as that one."""
        rb = self.replay_buffer_config
        if rb.get("type") != COST_BUFFER:
            super().validate()
            return
        self.replay_buffer_config = {**rb, "type": "PrioritizedEpisodeReplayBuffer"}
        try:
            super().validate()
        finally:
            self.replay_buffer_config = rb

    def get_default_rl_module_spec(self) -> RLModuleSpec:
        return RLModuleSpec(module_class=SACLagTorchRLModule)

    def get_default_learner_class(self) -> type:
        return SACLagTorchLearner

    def build_learner_connector(
        self, input_observation_space: Any, input_action_space: Any, device: Any = None
    ) -> Any:
        pipeline = super().build_learner_connector(input_observation_space, input_action_space, device=device)
        pipeline.insert_after(AddNextObservationsFromEpisodesToTrainBatch, AddCostsToBatch())
        return pipeline


def sac_lag_config(cfg: SACLagBaselineConfig, config: BaselineSACLagConfig | None = None) -> Any:
    config = sac_config(cfg, config if config is not None else BaselineSACLagConfig())  # type: ignore[arg-type]
    config.lagrange = dict(cfg.to_dict()["lagrange"])
    config.lagrange_init = cfg.lagrange.init
    return config


class BaselineSACLag(BaselineSAC):
    """SAC-Lag: :class:`BaselineSAC` plus the multiplier's step after every iteration."""

    @classmethod
    def get_default_config(cls) -> BaselineSACLagConfig:
        return BaselineSACLagConfig()

    def setup(self, config: Any) -> None:
        super().setup(config)
        self.lagrange = PIDLagrange.from_settings(from_mapping(LagrangeSettings, config.lagrange))

    def _send_lambda(self) -> None:
        value = self.lagrange.value
        self.learner_group.foreach_learner(lambda learner: learner.set_lambda(value))

    def train(self) -> dict[str, Any]:
        result = super().train()
        episode_cost = float((result.get("env_runners") or {}).get("env/cost", float("nan")))
        self.lagrange.update(episode_cost)
        self._send_lambda()
        result["wmrmoe/lambda"] = self.lagrange.value
        return result

    def get_state(self, *args: Any, **kwargs: Any) -> dict[str, Any]:
        state = super().get_state(*args, **kwargs)
        state["wmrmoe_lagrange"] = self.lagrange.state_dict()
        return state

    def set_state(self, state: dict[str, Any]) -> None:
        super().set_state(state)
        if "wmrmoe_lagrange" in state:
            self.lagrange.load_state_dict(state["wmrmoe_lagrange"])
            self._send_lambda()


# -- CVPO on the same module and replay ----------------------------------------------------------
class CVPOTorchRLModule(SACLagTorchRLModule):
    """SAC-Lag's module plus a Polyak target of the policy: CVPO's ``pi_old``, from which the
    E-step samples and around which the M-step's trust region lies."""

    def make_target_networks(self) -> None:
        super().make_target_networks()
        self.target_pi_encoder = make_target_network(self.pi_encoder)
        self.target_pi = make_target_network(self.pi)

    def get_non_inference_attributes(self) -> list[str]:
        return [*super().get_non_inference_attributes(), "target_pi", "target_pi_encoder"]

    def get_target_network_pairs(self) -> list[tuple[Any, Any]]:
        return [
            *super().get_target_network_pairs(),
            (self.pi_encoder, self.target_pi_encoder),
            (self.pi, self.target_pi),
        ]

    def _forward_train_continuous(self, batch: dict[str, Any]) -> dict[str, Any]:
        out = super()._forward_train_continuous(batch)
        with torch.no_grad():
            enc = self.target_pi_encoder({Columns.OBS: batch[Columns.OBS]})
            out["pi_old_inputs"] = self.target_pi(enc[ENCODER_OUT])
        return out


def _gaussian(inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The pre-squash Gaussian's mean and std of RLlib's squashed Gaussian inputs (its own clamp)."""
    from ray.rllib.utils.numpy import MAX_LOG_NN_OUTPUT, MIN_LOG_NN_OUTPUT

    loc, log_std = inputs.chunk(2, dim=-1)
    return loc, torch.clamp(log_std, MIN_LOG_NN_OUTPUT, MAX_LOG_NN_OUTPUT).exp()


class CVPOTorchLearner(SACTorchLearner):
    """Critics as SAC-Lag's (the reward target without SAC's entropy term), the policy by CVPO's
    E-step and M-step (:mod:`wmrmoe_ray.baselines.cvpo`); no temperature."""

    def build(self) -> None:
        super().build()
        from wmrmoe_ray.baselines.cvpo import qc_limit_from_episode_cost

        s = from_mapping(CVPOSettings, self.config.cvpo)
        self.cvpo = s
        self.qc_limit = qc_limit_from_episode_cost(s.cost_limit, self.config.gamma, s.episode_steps)
        self.eta, self.lam = 1.0, 0.0  # the E-step dual's last solution (its warm start)
        self.alpha_mu = self.alpha_sigma = float(s.alpha_init)

    def configure_optimizers_for_module(self, module_id: Any, config: Any = None) -> None:
        module = self._module[module_id]
        groups = {
            "qf": [*self.get_parameters(module.qf_encoder), *self.get_parameters(module.qf)],
            "qf_twin": [*self.get_parameters(module.qf_twin_encoder), *self.get_parameters(module.qf_twin)],
            "cf": [*self.get_parameters(module.cf_encoder), *self.get_parameters(module.cf)],
            "policy": [*self.get_parameters(module.pi_encoder), *self.get_parameters(module.pi)],
        }
        for name, params in groups.items():
            self.register_optimizer(
                module_id=module_id,
                optimizer_name=name,
                optimizer=torch.optim.Adam(params, eps=1e-7),
                params=params,
                lr_or_lr_schedule=config.actor_lr if name == "policy" else config.critic_lr,
            )

    def compute_loss_for_module(
        self, *, module_id: Any, config: Any, batch: dict[str, Any], fwd_out: Any
    ) -> Any:
        from wmrmoe_ray.baselines.cvpo import dual_step, e_step, m_step_loss

        module = self._module[module_id].unwrapped()
        s = self.cvpo
        alive = 1.0 - batch[Columns.TERMINATEDS].float()
        huber = torch.nn.HuberLoss(reduction="none", delta=1.0)
        target = (
            batch[Columns.REWARDS] + (config.gamma ** batch["n_step"]) * alive * fwd_out["q_target_next"]
        ).detach()
        qf_loss = torch.mean(batch["weights"] * huber(fwd_out[QF_PREDS], target))
        qf_twin_loss = torch.mean(batch["weights"] * huber(fwd_out[QF_TWIN_PREDS], target))
        cost_target = (batch[COST] + config.gamma * alive * fwd_out["qc_target_next"]).detach()
        cf_loss = torch.mean(batch["weights"] * (fwd_out["qc_pred"] - cost_target) ** 2)

        old_mu, old_std = _gaussian(fwd_out["pi_old_inputs"])
        bounds = module.get_train_action_dist_cls().from_logits(fwd_out["pi_old_inputs"])
        low, high = bounds.low, bounds.high  # the squashed Gaussian's action interval
        obs = batch[Columns.OBS]
        b, k = obs.shape[0], s.samples
        with torch.no_grad():  # E-step: K actions of pi_old per state, valued by the critics
            u = old_mu[:, None] + old_std[:, None] * torch.randn((b, k, old_mu.shape[-1]), device=obs.device)
            actions = torch.clamp(((torch.tanh(u) + 1.0) / 2.0) * (high - low) + low, low, high)
            flat = {Columns.OBS: obs.repeat_interleave(k, dim=0), Columns.ACTIONS: actions.reshape(b * k, -1)}
            q_r = module.compute_q_values(flat).reshape(b, k)
            q_c = module._qf_forward_train_helper(flat, module.cf_encoder, module.cf).reshape(b, k)
        est = e_step(q_r, q_c, s.e_kl, self.qc_limit, eta0=self.eta, lam0=self.lam)
        self.eta, self.lam = est.eta, est.lam
        mu, std = _gaussian(fwd_out[Columns.ACTION_DIST_INPUTS])
        policy_loss, kl_mu, kl_sigma = m_step_loss(
            u, est.weights.to(u.dtype), mu, std, old_mu, old_std, self.alpha_mu, self.alpha_sigma
        )
        self.alpha_mu = dual_step(self.alpha_mu, float(kl_mu.detach()), s.m_kl_mu, s.alpha_lr)
        self.alpha_sigma = dual_step(self.alpha_sigma, float(kl_sigma.detach()), s.m_kl_sigma, s.alpha_lr)
        self._temp_losses.update(
            {
                (module_id, "qf_loss"): qf_loss,
                (module_id, "qf_twin_loss"): qf_twin_loss,
                (module_id, "cf_loss"): cf_loss,
                (module_id, "policy_loss"): policy_loss,
            }
        )
        self.metrics.log_dict(
            {
                "policy_loss": policy_loss,
                "qf_loss": qf_loss,
                "cost_critic_loss": cf_loss,
                "estep_eta": est.eta,
                "estep_lambda": est.lam,
                "estep_kl": est.kl,
                "estep_qc": est.expected_qc,
                "qc_limit": self.qc_limit,
                "mstep_kl_mu": kl_mu,
                "mstep_kl_sigma": kl_sigma,
                "alpha_mu": self.alpha_mu,
                "alpha_sigma": self.alpha_sigma,
                "cost_mean": torch.mean(batch[COST]),
            },
            key=module_id,
            window=1,
        )
        return qf_loss + qf_twin_loss + cf_loss + policy_loss


class BaselineCVPOConfig(BaselineSACLagConfig):
    def __init__(self, algo_class: type | None = None) -> None:
        super().__init__(algo_class=algo_class or BaselineCVPO)
        self.algo_name = "cvpo"
        self.cvpo: dict[str, Any] = {}

    def get_default_rl_module_spec(self) -> RLModuleSpec:
        return RLModuleSpec(module_class=CVPOTorchRLModule)

    def get_default_learner_class(self) -> type:
        return CVPOTorchLearner


def cvpo_config(cfg: CVPOBaselineConfig, config: BaselineCVPOConfig | None = None) -> Any:
    config = sac_config(cfg, config if config is not None else BaselineCVPOConfig())  # type: ignore[arg-type]
    config.cvpo = dict(cfg.to_dict()["cvpo"])
    return config


class BaselineCVPO(BaselineSAC):
    """CVPO: :class:`BaselineSAC`'s counters and policy file; its multipliers live in the learner."""

    @classmethod
    def get_default_config(cls) -> BaselineCVPOConfig:
        return BaselineCVPOConfig()

    def train(self) -> dict[str, Any]:
        result = super().train()
        learner = (result.get("learners") or {}).get("default_policy") or {}
        result["wmrmoe/lambda"] = float(learner.get("estep_lambda", float("nan")))
        return result
