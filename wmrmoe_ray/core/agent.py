"""The acting side of WM-RMoE for B environments: posterior update, then plan (or prefill).

One call of :meth:`Agent.step` is one control step of paper Fig. 1: the RSSM posterior absorbs the
new observation, the router splits the candidate budget, GMM-CCEM plans in latent space, the first
action of the best plan is executed, and the final GMM is kept as the next step's memory expert.
Only with ``safety.layer = "rule"`` (opt-in, not the method) does the rule safety layer
(:mod:`wmrmoe_ray.core.safety`) then reshape or replace that action.
Both the RLlib RLModule (training, on the env runners) and the evaluation policy (single env) call
this, so what is evaluated is exactly what was trained.

The agent state is a flat dict of tensors with leading dim B (RLlib keeps it per env between
steps): the RSSM ``deter`` and ``stoch``, ``prev_action``, and the planner memory (``mem_*``).

Modes: ``"plan"`` (GMM-CCEM), ``"rule"`` (the IDM-MOBIL expert plus Gaussian noise),
``"explore"`` (the prefill policy: the rule expert plus noise, in a fraction of the episodes an
aggressive variant of it (higher desired speed, short headway), and *bursts* of one action held
for several steps, half of them swerves, so that the world model sees road departures and
collisions before the planner relies on its cost predictions) and ``"random"`` (uniform actions).
Every mode updates the posterior, so switching modes mid-episode is seamless.
"""

from __future__ import annotations

from typing import Any, Literal

import torch

from wmrmoe_ray.core.config import MethodConfig, MethodParts
from wmrmoe_ray.core.experts import PlannerMemory
from wmrmoe_ray.core.planner import PlanTrace, plan
from wmrmoe_ray.core.router import N_EXPERTS, summary_dim
from wmrmoe_ray.core.rule_expert import RuleExpert, exploring_rule_config
from wmrmoe_ray.core.safety import RuleSafetyLayer

Mode = Literal["plan", "actor", "explore", "rule", "random"]

TRACE_COLUMNS: dict[str, tuple[int, ...]] = {
    # what the learner needs for router distillation (eq. L_gate), per step
    "planned": (),  # 1 where the planner acted (the other columns are meaningful only there)
    "g_summary": (summary_dim(),),  # router input G_{t-1}
    "u_prev": (),  # router input U_{t-1} / (H A)
    "elite_share": (N_EXPERTS,),  # y_raw
    "uncertainty": (),  # U_t / (H A), the input of sigma(U_t)
    "advantage": (),  # A_raw
    # episode metrics
    "router_weights": (N_EXPERTS,),
    "feasible_frac": (),
    "fallback": (),
    "shielded": (),  # 1 where the rule safety layer's shield replaced the plan's action (layer on only)
    "plan_cost": (),
    # each expert's first-iteration proposals (0 where it had none): its share of the N candidates,
    # their mean R and C in the model and the share of them within d_H; why an expert earns elites
    "budget_share": (N_EXPERTS,),
    "expert_return": (N_EXPERTS,),
    "expert_cost": (N_EXPERTS,),
    "expert_feasible": (N_EXPERTS,),
}


def _expert_proposals(tr: PlanTrace, budget: float) -> dict[str, torch.Tensor]:
    """Per expert, over its first-iteration candidates: ``budget_share`` (B, K), the mean R and C
    (``expert_return``, ``expert_cost``) and the share within ``budget`` (``expert_feasible``);
    0 for an expert with no candidate."""
    onehot = torch.nn.functional.one_hot(tr.candidate_expert, N_EXPERTS).to(tr.candidate_return.dtype)
    count = onehot.sum(1)  # (B, K)
    denom = count.clamp(min=1.0)

    def mean(x: torch.Tensor) -> torch.Tensor:
        return torch.einsum("bn,bnk->bk", x, onehot) / denom

    feasible = (tr.candidate_cost <= budget).to(onehot.dtype)
    return {
        "budget_share": count / tr.candidate_expert.shape[1],
        "expert_return": mean(tr.candidate_return),
        "expert_cost": mean(tr.candidate_cost),
        "expert_feasible": mean(feasible),
    }


class Agent:
    """Acting with the parts of :func:`wmrmoe_ray.core.config.build_parts`."""

    def __init__(self, parts: MethodParts, cfg: MethodConfig) -> None:
        self.parts = parts
        self.cfg = cfg
        self.device = parts.world_model.device
        t = cfg.training
        self._aggressive = RuleExpert(
            parts.rule.layout,
            exploring_rule_config(
                parts.rule.cfg, v0=t.prefill_aggressive_v0, time_wanted=t.prefill_aggressive_headway
            ),
        )
        # hand rules around the plan's action: only with safety.layer = "rule" (not the method)
        self.safety = (
            RuleSafetyLayer(
                cfg.safety, cfg.planner.cost_budget, rule_cfg=parts.rule.cfg, layout=parts.rule.layout
            )
            if cfg.safety.on
            else None
        )
        # keep_plan: the last planned step's full PlanTrace and the planner's inputs stay in
        # ``last_plan`` (the plan recorder's figures; off while training and evaluating)
        self.keep_plan = False
        self.last_plan: dict[str, Any] = {}

    # -- state ---------------------------------------------------------------------------
    def initial_state(self, batch: int) -> dict[str, torch.Tensor]:
        wm, pc = self.parts.world_model, self.cfg.planner
        latent = wm.initial_state(batch)
        memory = PlannerMemory.initial(
            batch, pc.horizon, pc.action_dim, pc.n_components, pc.init_std, device=self.device
        )
        state = {
            "deter": latent["deter"].clone(),
            "stoch": latent["stoch"].clone(),
            "prev_action": torch.zeros(batch, pc.action_dim, device=self.device),
            # "explore" prefill: steps left in the current burst, its action, aggressive episode
            "burst_left": torch.zeros(batch, device=self.device),
            "burst_action": torch.zeros(batch, pc.action_dim, device=self.device),
            "burst_random": torch.zeros(batch, device=self.device),  # 1: a fresh uniform action each step
            "aggressive": torch.zeros(batch, device=self.device),
            # steps the rule safety layer's shield stays on (safety.dwell)
            "shield_left": torch.zeros(batch, device=self.device),
        }
        state.update({f"mem_{k}": v.clone() for k, v in memory.as_dict().items()})
        state["mem_valid"] = state["mem_valid"].float()
        return state

    # -- one step ------------------------------------------------------------------------
    @torch.no_grad()
    def step(
        self,
        state: dict[str, torch.Tensor],
        obs: torch.Tensor,
        is_first: torch.Tensor,
        *,
        lagrange_lambda: float,
        generator: torch.Generator,
        mode: Mode = "plan",
        noise: float = 0.0,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """``obs (B, D)``, ``is_first (B,)`` -> ``(action (B, A), next state, trace columns)``."""
        wm, parts, B = self.parts.world_model, self.parts, obs.shape[0]
        obs = obs.to(self.device, torch.float32)
        first = is_first.to(self.device).bool().reshape(B)
        latent = {"deter": state["deter"], "stoch": state["stoch"]}
        post, _ = wm.obs_step(latent, state["prev_action"], obs, first, generator=generator)
        memory = PlannerMemory.from_dict(
            {k[len("mem_") :]: v for k, v in state.items() if k.startswith("mem_")}
        ).reset(first)

        trace = {k: torch.zeros(B, *shape, device=self.device) for k, shape in TRACE_COLUMNS.items()}
        shield_left = torch.zeros_like(state["shield_left"])  # only the safety layer's shield dwells
        extra: dict[str, torch.Tensor] = {}  # the explore prefill's updated state
        if mode == "plan":
            action, memory, shield_left = self._plan_action(
                state, post, obs, first, memory, trace, lagrange_lambda, generator
            )
        elif mode == "actor":  # the latent SAC-Lag actor alone, its mode (SafeDreamer's BSRP-Lag)
            action = parts.expert.actor.mode(wm.features(post))
        elif mode == "rule":
            action = parts.rule(obs)
        elif mode == "explore":
            action, extra = self._explore(state, obs, first, generator)
        elif mode == "random":
            action = torch.rand(B, self.cfg.planner.action_dim, generator=generator, device=self.device)
            action = 2.0 * action - 1.0
        else:
            raise ValueError(f"unknown agent mode {mode!r}; use plan, actor, explore, rule or random")
        if noise > 0.0:
            action = action + noise * torch.randn(action.shape, generator=generator, device=self.device)
        if mode == "explore":  # bursts replace the noisy rule action while they last
            in_burst = extra["burst_left"] > 0
            action = torch.where(in_burst[:, None], extra["burst_action"], action)
            extra["burst_left"] = (extra["burst_left"] - 1).clamp(min=0)
        action = action.clamp(-1.0, 1.0)
        next_state = self._next_state(state, post, action, shield_left, memory, extra)
        return action, next_state, trace

    @staticmethod
    def _next_state(
        state: dict[str, torch.Tensor],
        post: dict[str, torch.Tensor],
        action: torch.Tensor,
        shield_left: torch.Tensor,
        memory: PlannerMemory,
        extra: dict[str, torch.Tensor],
    ) -> dict[str, torch.Tensor]:
        """The state after a step: the posterior, the executed action, the prefill's and the shield's
        counters (``extra``: the explore prefill's updated ones) and the planner's memory."""
        next_state = {
            "deter": post["deter"],
            "stoch": post["stoch"],
            "prev_action": action,
            "burst_left": state["burst_left"],
            "burst_action": state["burst_action"],
            "burst_random": state["burst_random"],
            "aggressive": state["aggressive"],
            "shield_left": shield_left,
            **extra,
        }
        mem = memory.as_dict()
        mem["valid"] = mem["valid"].float()
        next_state.update({f"mem_{k}": v for k, v in mem.items()})
        return next_state

    def _keep_plan(
        self,
        trace: PlanTrace,
        post: dict[str, torch.Tensor],
        obs: torch.Tensor,
        prev_action: torch.Tensor,
        lagrange_lambda: float,
    ) -> None:
        """With ``keep_plan``: the decision's full trace and the planner's inputs in ``last_plan``."""
        if self.keep_plan:
            self.last_plan = {
                "trace": trace,
                "post": post,
                "obs": obs,
                "prev_action": prev_action,
                "lagrange_lambda": float(lagrange_lambda),
            }

    def _plan_action(
        self,
        state: dict[str, torch.Tensor],
        post: dict[str, torch.Tensor],
        obs: torch.Tensor,
        first: torch.Tensor,
        memory: PlannerMemory,
        trace: dict[str, torch.Tensor],
        lagrange_lambda: float,
        generator: torch.Generator,
    ) -> tuple[torch.Tensor, PlannerMemory, torch.Tensor]:
        """The method's action (GMM-CCEM), then the opt-in safety layer's; fills ``trace`` in place.
        Returns ``(action, the planner's memory, the shield's steps left)``."""
        parts, B = self.parts, obs.shape[0]
        wm = parts.world_model
        shield_left = torch.zeros_like(state["shield_left"])
        prev_action = state["prev_action"] * (~first)[:, None].float()  # env: zeros at reset
        result = plan(
            wm,
            post,
            obs,
            self.cfg.planner,
            generator=generator,
            actor=parts.expert.actor if self.cfg.planner.use_rl_expert else None,
            rule=parts.rule if self.cfg.planner.use_rule_expert else None,
            router=None if self.cfg.planner.uniform_router else parts.router,
            memory=memory,
            lagrange_lambda=float(lagrange_lambda),
            critic=parts.expert.values if self.cfg.planner.terminal_value else None,
            prev_action=prev_action,
        )
        action, memory, tr = result.action, result.memory, result.trace
        self._keep_plan(tr, post, obs, prev_action, lagrange_lambda)
        shielded = torch.zeros(B, device=self.device)
        if self.safety is not None:  # the opt-in layer, after the method has chosen
            out = self.safety(action, tr.plan_cost, prev_action, obs, state["shield_left"] * (~first).float())
            action, shielded = out.action, out.shielded.float()
            shield_left = out.left.to(shield_left.dtype)
        n = tr.candidate_expert.shape[1]
        trace.update(
            planned=torch.ones(B, device=self.device),
            g_summary=tr.g_summary,
            u_prev=tr.u_prev,
            elite_share=tr.elite_share,
            uncertainty=tr.uncertainty_per_dim,
            advantage=tr.advantage,
            router_weights=tr.router_weights,
            feasible_frac=tr.feasible_count.float() / n,
            fallback=tr.fallback.float(),
            shielded=shielded,
            plan_cost=tr.plan_cost,
            **_expert_proposals(tr, self.cfg.planner.cost_budget),
        )
        return action, memory, shield_left

    def _explore(
        self, state: dict[str, torch.Tensor], obs: torch.Tensor, first: torch.Tensor, gen: torch.Generator
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The "explore" prefill policy's mean action and its updated burst/episode state."""
        t, dev = self.cfg.training, self.device
        B = obs.shape[0]

        def u(*shape: int) -> torch.Tensor:
            return torch.rand(*shape, generator=gen, device=dev)

        aggressive = torch.where(first, (u(B) < t.prefill_aggressive_prob).float(), state["aggressive"])
        burst_left = torch.where(first, torch.zeros(B, device=dev), state["burst_left"])
        action = torch.where(aggressive[:, None] > 0.5, self._aggressive(obs), self.parts.rule(obs))
        start = (burst_left <= 0) & (u(B) < t.prefill_burst_prob)
        lo, hi = t.prefill_burst_len
        length = torch.floor(lo + u(B) * (hi - lo + 1)).clamp(max=hi)
        swerve = u(B) < 0.5
        swerve_action = torch.stack([2 * u(B) - 1, t.prefill_burst_steer * (2 * u(B) - 1)], -1)
        accel_action = torch.stack([0.3 + 0.7 * u(B), torch.zeros(B, device=dev)], -1)
        new_action = torch.where(swerve[:, None], swerve_action, accel_action)
        burst_action = torch.where(start[:, None], new_action, state["burst_action"])
        burst_left = torch.where(start, length, burst_left)
        extra = {"burst_left": burst_left, "burst_action": burst_action, "aggressive": aggressive}
        if t.prefill_random_bursts > 0.0:  # (no draws when off: the stream stays as it was)
            rand = torch.where(start, (u(B) < t.prefill_random_bursts).float(), state["burst_random"])
            fresh = 2.0 * u(B, self.cfg.planner.action_dim) - 1.0
            extra["burst_action"] = torch.where((rand > 0.5)[:, None], fresh, burst_action)
            extra["burst_random"] = rand
        return action, extra
