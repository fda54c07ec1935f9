"""GMM-CCEM: GMM-guided constrained cross-entropy planning in latent space (paper Sec. III-C).

:func:`plan` is a pure function of its inputs plus an explicit warm start (``memory``), batched
over B envs x N candidates, deterministic under a ``torch.Generator`` (given dynamics that are
deterministic or take ``generator=`` in ``img_step``), and never modifies its inputs. Stages
(TD-MPC2 ``_plan`` style, commented blocks below):

- Stage I: router weights ``w_t = g(s_t, G_{t-1}, U_{t-1})`` (or uniform) -> candidate split
  (:func:`wmrmoe_ray.core.router.split_budget`).
- Stage II: N sequences from the experts' mixture (eq. mixture_dist), rolled out H steps in
  parallel through the dynamics; ``R = sum_k gamma^k alive_k r_k``, ``C = sum_k gamma_c^k alive_k c_k``
  with ``alive_k = prod_{j<k} cont_j`` (the step that ends an episode still counts its reward and
  cost: a collision's cost is paid). Iterations after the first sample the refit GMM. Sampled
  noise is white, or AR(1) along the horizon with ``noise_correlation`` (docs/PLANNER.md).
- Stage III: feasible iff ``C <= d_H``; elites = the E best returns among the feasible; when fewer
  than E are feasible, the E lowest costs (SafeDreamer's rule), traced as ``fallback``.
- Stage IV: EM refit of an M-component diagonal GMM on the elites (warm-started from the previous
  iteration's GMM, from the memory expert's shifted GMM in the first iteration, else k-means++).
- After I iterations: execute the first action of the best plan (receding horizon), and
  ``U_t`` = the KL entropy estimate of the final GMM (eq. U_t, :func:`wmrmoe_ray.core.gmm.entropy_kl`).

Decisions where the paper is silent (docs/PLANNER.md):

- expert of a candidate: in the first iteration the expert that proposed it; later candidates
  descend from the elites their GMM component was fitted to, and inherit an expert index drawn
  from that component's responsibility-weighted elite labels (lineage), so the final elite set's
  expert shares (the distillation target ``y_raw``) credit the experts whose proposals survived;
- every GMM proposal (memory expert, later iterations) includes its M component means as
  deterministic candidates; with ``elite_carry`` the previous iteration's elites (with their
  evaluated return and cost) compete again in the next iteration's elite selection;
- best plan: the final GMM's M component means are evaluated by one more (B x M) rollout; the
  best plan is, among them and the final iteration's candidates (which include the sampling GMM's
  means and the carried elites), the feasible one with the highest return, else the one with the
  lowest cost. A component mean is an average of elites, so in a unimodal problem it is usually
  both the best plan and a more precise first action than any single sample; in a multimodal one
  each mean stays inside its mode. ``execute="top_component"`` instead executes the heaviest final
  component's mean, a distribution summary like plain CEM's (used to check the mode-averaging
  claim honestly). Plain CEM (``plain_cem``) fits one Gaussian and executes its final mean, as CEM
  does; its evaluated return and cost are traced all the same (``plan_return``, ``plan_cost``);
- ``lagrange_lambda`` enters (a) the optional terminal value ``gamma^H alive_H (v_r - lambda v_c)``
  added to R when ``terminal_value`` is on and a critic is passed (off by default, as in the
  paper, whose constraint is the H-step budget), and (b) the traced advantage
  ``A_raw = J(plan) - mean_n J(first-iteration candidate n)`` with ``J = R - lambda C``;
- executed: the first action of the chosen plan, always (``PlanResult.action``); anything that
  overrides or reshapes it by hand rules (shield, acceleration envelope, hold) is the separate,
  opt-in rule safety layer (:mod:`wmrmoe_ray.core.safety`), not the planner's. Off by default and
  in every preset (hand-coded return terms, not the paper's): ``comfort_weight`` adds the env's
  known comfort term of the actions to R; ``speed_value_steps`` adds the env's known efficiency
  reward of the decoded final speed at the horizon. ``mean_momentum`` (off everywhere:
  measured not to help) pulls the final GMM means toward the previous decision's shifted means.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, NamedTuple

import torch
from torch.nn import functional as F

from wmrmoe_ray.core.experts import (
    EXPERT_NAMES,
    MEMORY,
    N_EXPERTS,
    RL,
    RULE,
    PlannerMemory,
    RuleProposals,
    correlate_in_time,
    gmm_slot_actions,
    memory_gmm,
    rl_actions,
)
from wmrmoe_ray.core.gmm import GMM, entropy_kl, fit_em, init_kmeanspp, standard_normal
from wmrmoe_ray.core.imagination import PackedRSSM, kernel_for
from wmrmoe_ray.core.layout import ACTION_DIM, DEFAULT_LAYOUT, EGO_FEATURES, efficiency_reward
from wmrmoe_ray.core.protocols import LatentActor, LatentDynamics, State, expand_state
from wmrmoe_ray.core.router import (
    Router,
    enabled_mask,
    masked_uniform,
    slot_experts,
    split_budget,
    summarize_memory,
)
from wmrmoe_ray.core.rule_expert import RuleExpert
from wmrmoe_ray.core.strict_config import ConfigError, check_range

VX = EGO_FEATURES.index("vx")  # the ego's longitudinal speed in the observation
_VX_OFFSET, _VX_SCALE = (float(a[VX]) for a in DEFAULT_LAYOUT.offsets_scales())  # its normalisation

Critic = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
"""``feat (..., F) -> (v_r (...), v_c (...))``: reward and cost values for the terminal value."""


@dataclass(frozen=True)
class PlannerConfig:
    """GMM-CCEM settings (paper Sec. III-C); action units are the normalised [-1, 1] ones."""

    horizon: int = 15  # H [steps at 10 Hz] (paper: 5/10/15/20, 15 best)
    candidates: int = 1024  # N sequences per iteration (paper: "thousands")
    iterations: int = 4  # I (SafeDreamer 6, OmniSafe 5, TD-MPC2 6)
    elites: int = 64  # E (SafeDreamer 50, OmniSafe and TD-MPC2 64)
    components: int = 4  # M of the GMM
    em_iters: int = 3  # EM iterations per refit (warm-started)
    action_dim: int = ACTION_DIM  # A
    gamma: float = 0.99  # reward discount
    gamma_c: float = 1.0  # gamma_c of the feasibility check (paper: in (0, 1])
    # d_H: budget of the discounted H-step cost [cost units]; a collision costs 5 (0.23: decision 0003)
    cost_budget: float = 0.23
    init_std: float = 0.5  # prior std of the memory expert; also the cap of every GMM std
    min_std: float = 0.05  # floor of every GMM std (the variance floor of EM)
    memory_perturb_std: float = 0.1  # memory expert: std added in quadrature to the shifted GMM
    memory_weight_floor: float = 0.05  # memory expert: mixing weights pulled toward uniform by this
    rule_imagined: Literal["decoded", "hold"] = "decoded"  # rule expert after step 0 (experts.py)
    imagine_sample: bool = True  # sample latents in imagination (False: their mode), if supported
    # the final choice re-rolls the last elites and the GMM's means this many times more (fresh
    # latent samples, open loop on the actions they took) and judges them by the mean return and
    # the mean (or max) cost over those samples, not by the one sample that made them elites
    # (0: off, the paper's choice; docs/PLANNER.md "Re-scored choice")
    rescore_samples: int = 0
    rescore_cost: Literal["mean", "max"] = "mean"
    elite_carry: bool = True  # previous iteration's elites compete again
    execute: Literal["best_plan", "top_component"] = "best_plan"  # GMM-CCEM's executed action
    terminal_value: bool = False  # add gamma^H (v_r - lambda v_c) at the horizon (needs critic=)
    uniform_router: bool = False  # ablation "w/o Router": uniform weights over the enabled experts
    # with uniform_router: fixed expert weights (RL, memory, rule) in place of the uniform ones, e.g.
    # SafeDreamer's share of actor trajectories among the CEM's samples (docs/BASELINES.md); () = uniform
    fixed_weights: tuple[float, ...] = ()
    use_rl_expert: bool = True  # ablation "w/o RL Expert" when false
    use_memory_expert: bool = True  # ablation "w/o GMM Expert" when false
    use_rule_expert: bool = True  # ablation "w/o Rule Expert" when false
    plain_cem: bool = False  # one Gaussian, executes its final mean (the CEM baseline)
    # known comfort term (docs/PLANNER.md): R -= comfort_weight * sum_k gamma^k alive_k
    # (w_a |a_k - a_{k-1}| + w_s |delta_k - delta_{k-1}|), a_{-1} = the executed previous action
    comfort_weight: float = 0.0
    comfort_action_weights: tuple[float, float] = (0.2, 1.0)  # (w_a, w_s): the env's reward.w_a, w_s
    comfort_steps: int = 0  # steps k < comfort_steps of the term (0: all H; 1: the executed change only)
    # known efficiency value at the horizon (docs/PLANNER.md): R += gamma^H alive_H
    # sum_{j<K} gamma^j r_effi(v_H), the env's efficiency reward of the decoded final speed held for
    # K = speed_value_steps more steps (0: off)
    speed_value_steps: int = 0
    speed_value_cost: float = 0.0  # the value fades linearly to 0 at this predicted C (0: no fading)
    speed_value_range: tuple[float, float] = (10.0, 30.0)  # [v_min, v_max]: the env's reward.speed_range
    # the final GMM's means are pulled toward the memory expert's shifted means of the previous
    # decision: mu <- (1 - m) mu + m mu_shifted (0: off; docs/PLANNER.md "Mean momentum")
    mean_momentum: float = 0.0
    # the sampled candidates' noise is AR(1) along the horizon with this step-to-step correlation
    # (GMM samples and the rule expert's noise; per-step std unchanged; 0: white noise);
    # smooth sequences, so the comfort term can be priced over the whole horizon (docs/PLANNER.md
    # "Correlated noise")
    noise_correlation: float = 0.0
    # how the imagination steps are computed (the same plans either way, to float32 rounding;
    # docs/PLANNER.md "Kernels"): "native" (default) is the packed RSSM step with its elementwise
    # work in C (core/native_step.py; the fused step where no C compiler or no AVX2 is there, or
    # on a GPU), "fused" the packed step in torch alone (core/imagination.py), "compiled" that
    # through torch.compile, "reference" steps through the LatentDynamics protocol (also the
    # path of any dynamics that is not an RSSMWorldModel)
    kernel: Literal["fused", "native", "compiled", "reference"] = "native"

    def validate(self) -> None:
        check_range("planner.horizon", self.horizon, 1, 200)
        check_range("planner.candidates", self.candidates, 2)
        check_range("planner.iterations", self.iterations, 1, 100)
        check_range("planner.em_iters", self.em_iters, 1, 100)
        check_range("planner.action_dim", self.action_dim, 1)
        check_range("planner.components", self.components, 1, 64)
        check_range("planner.elites", self.elites, 1)
        if self.elites > self.candidates:
            raise ConfigError(
                f"planner.elites={self.elites} exceeds planner.candidates={self.candidates}; "
                f"lower elites (e.g. {max(1, self.candidates // 8)}) or raise candidates."
            )
        if self.n_components > self.elites:
            raise ConfigError(
                f"planner.components={self.components} exceeds planner.elites={self.elites}: EM cannot "
                "fit more components than elites; raise elites or lower components."
            )
        check_range("planner.gamma", self.gamma, 0.0, 1.0, lo_open=True)
        check_range("planner.gamma_c", self.gamma_c, 0.0, 1.0, lo_open=True)
        check_range("planner.cost_budget", self.cost_budget, 0.0)
        check_range("planner.init_std", self.init_std, 0.0, 2.0, lo_open=True)
        check_range("planner.min_std", self.min_std, 0.0, self.init_std, lo_open=True)
        check_range("planner.memory_perturb_std", self.memory_perturb_std, 0.0, 2.0)
        check_range("planner.memory_weight_floor", self.memory_weight_floor, 0.0, 1.0, hi_open=True)
        check_range("planner.comfort_weight", self.comfort_weight, 0.0, 100.0)
        check_range("planner.comfort_steps", self.comfort_steps, 0, 200)
        check_range("planner.speed_value_steps", self.speed_value_steps, 0, 10_000)
        check_range("planner.speed_value_cost", self.speed_value_cost, 0.0)
        check_range("planner.mean_momentum", self.mean_momentum, 0.0, 1.0, hi_open=True)
        check_range("planner.noise_correlation", self.noise_correlation, 0.0, 1.0, hi_open=True)
        lo, hi = (float(v) for v in self.speed_value_range)
        if not 0.0 <= lo < hi:
            raise ConfigError(
                f"planner.speed_value_range={self.speed_value_range!r}: give [v_min, v_max] with "
                "0 <= v_min < v_max, the env's reward.speed_range, e.g. [10, 30]"
            )
        if len(self.comfort_action_weights) != 2 or min(self.comfort_action_weights) < 0.0:
            raise ConfigError(
                f"planner.comfort_action_weights={self.comfort_action_weights!r}: give two weights "
                ">= 0 (w_a, w_s), e.g. [0.2, 1.0] (the env's reward.w_a, reward.w_s)."
            )
        self._validate_rescore()
        if self.kernel not in ("fused", "native", "compiled", "reference"):
            raise ConfigError(
                f"planner.kernel={self.kernel!r}; choose 'native' (default), 'fused', 'compiled' or "
                "'reference'."
            )
        if not (self.use_rl_expert or self.use_memory_expert or self.use_rule_expert):
            raise ConfigError(
                "planner: every expert is disabled (use_rl_expert, use_memory_expert, use_rule_expert); "
                "enable at least one."
            )
        self._validate_fixed_weights()

    def _validate_fixed_weights(self) -> None:
        w = tuple(float(v) for v in self.fixed_weights)
        if not w:
            return
        if not self.uniform_router:
            raise ConfigError(
                f"planner.fixed_weights={list(w)} replaces the router's weights; set "
                "planner.uniform_router=true with it, or fixed_weights=[] to keep the router."
            )
        if len(w) != 3 or min(w) < 0.0:
            raise ConfigError(
                f"planner.fixed_weights={list(w)}: give three weights >= 0 (RL, memory, rule), "
                "e.g. [0.05, 0.95, 0]."
            )
        on = (self.use_rl_expert, self.use_memory_expert, self.use_rule_expert)
        names = ("use_rl_expert", "use_memory_expert", "use_rule_expert")
        off = [n for n, v, o in zip(names, w, on, strict=True) if v > 0.0 and not o]
        if off:
            raise ConfigError(
                f"planner.fixed_weights={list(w)} gives weight to a disabled expert ({', '.join(off)} is "
                "false); set its weight to 0 or enable it."
            )
        if sum(v for v, o in zip(w, on, strict=True) if o) <= 0.0:
            raise ConfigError(f"planner.fixed_weights={list(w)}: give an enabled expert a weight > 0.")

    def _validate_rescore(self) -> None:
        check_range("planner.rescore_samples", self.rescore_samples, 0, 1024)
        if self.rescore_cost not in ("mean", "max"):
            raise ConfigError(f"planner.rescore_cost={self.rescore_cost!r}; choose 'mean' or 'max'.")
        needs = not self.plain_cem and self.execute == "best_plan" and self.imagine_sample
        if self.rescore_samples and not needs:
            raise ConfigError(
                f"planner.rescore_samples={self.rescore_samples} re-scores the best-plan choice with fresh "
                "latent samples; it needs execute='best_plan', plain_cem=false and imagine_sample=true "
                "(set rescore_samples=0 otherwise)."
            )

    @property
    def n_components(self) -> int:
        """M actually fitted: 1 for plain CEM."""
        return 1 if self.plain_cem else self.components

    def enabled(self, device: torch.device | str = "cpu") -> torch.Tensor:
        """(K,) bool: which experts propose candidates (RL, MEMORY, RULE)."""
        return enabled_mask(self.use_rl_expert, self.use_memory_expert, self.use_rule_expert, device)


class PlanTrace(NamedTuple):
    """Everything one decision leaves for distillation, metrics and figures (per env)."""

    router_weights: torch.Tensor  # (B, K) router output (uniform under the ablation)
    budget: torch.Tensor  # (B, K) long: first-iteration candidates per expert
    g_summary: torch.Tensor  # (B, 2A+3) router input from G_{t-1}
    u_prev: torch.Tensor  # (B,) router input U_{t-1} / (H A)
    uncertainty: torch.Tensor  # (B,) U_t [nats] of the final GMM (eq. U_t)
    uncertainty_per_dim: torch.Tensor  # (B,) U_t / (H A): the input of sigma(U_t)
    elite_expert: torch.Tensor  # (B, E) long: expert (lineage) of each final elite
    elite_share: torch.Tensor  # (B, K) y_raw of eq. target_rectification (raw distillation target)
    elite_first_actions: torch.Tensor  # (B, E, A)
    feasible_count: torch.Tensor  # (B,) long: feasible among the final iteration's N candidates
    fallback: torch.Tensor  # (B,) bool: final elites were the lowest-cost ones (< E feasible in the pool)
    fallback_iterations: torch.Tensor  # (B,) long: iterations that took the fallback
    gmm_weights: torch.Tensor  # (B, M)
    gmm_means: torch.Tensor  # (B, M, H, A)
    gmm_stds: torch.Tensor  # (B, M, H, A)
    candidate_first_actions: torch.Tensor  # (B, N, A): first iteration (the experts' proposals)
    candidate_expert: torch.Tensor  # (B, N) long: expert of each first-iteration candidate
    candidate_return: torch.Tensor  # (B, N) R of each first-iteration candidate (in the model)
    candidate_cost: torch.Tensor  # (B, N) C of each first-iteration candidate
    plan_return: torch.Tensor  # (B,) R of the executed plan (evaluated in the model)
    plan_cost: torch.Tensor  # (B,) C of the executed plan
    plan_feasible: torch.Tensor  # (B,) bool: plan_cost <= d_H
    advantage: torch.Tensor  # (B,) A_raw = J(plan) - mean J(first-iteration candidates), J = R - lambda C
    plan: torch.Tensor  # (B, H, A): the sequence whose first action is executed

    def metrics(self) -> dict[str, float]:
        """``planner/...`` means over the batch."""
        n = self.candidate_expert.shape[1]
        out = {
            "planner/feasible_frac": float(self.feasible_count.float().mean() / n),
            "planner/fallback": float(self.fallback.float().mean()),
            "planner/uncertainty": float(self.uncertainty.mean()),
            "planner/uncertainty_per_dim": float(self.uncertainty_per_dim.mean()),
            "planner/plan_return": float(self.plan_return.mean()),
            "planner/plan_cost": float(self.plan_cost.mean()),
            "planner/plan_feasible": float(self.plan_feasible.float().mean()),
            "planner/advantage": float(self.advantage.mean()),
        }
        for k, name in enumerate(EXPERT_NAMES):
            out[f"planner/w_{name}"] = float(self.router_weights[:, k].mean())
            out[f"planner/elite_share_{name}"] = float(self.elite_share[:, k].mean())
        return out


class PlanResult(NamedTuple):
    action: torch.Tensor  # (B, A) in [-1, 1]: the chosen plan's first action (what the method executes)
    memory: PlannerMemory  # warm start for the next decision (final GMM, U_t)
    trace: PlanTrace


@functools.lru_cache(maxsize=32)
def _step_kwargs(cls: type) -> tuple[bool, bool]:
    params = inspect.signature(cls.img_step).parameters  # type: ignore[attr-defined]
    return "generator" in params, "sample" in params


def _img_step(
    dynamics: LatentDynamics, state: State, action: torch.Tensor, generator: torch.Generator, sample: bool
) -> State:
    """``img_step`` with our generator (and sampling mode) where the dynamics take them."""
    has_gen, has_sample = _step_kwargs(type(dynamics))
    kwargs: dict[str, object] = {}
    if has_gen:
        kwargs["generator"] = generator
    if has_sample:
        kwargs["sample"] = sample
    return dynamics.img_step(state, action, **kwargs)  # type: ignore[call-arg]


def _best_index(ret: torch.Tensor, cost: torch.Tensor, budget: float) -> torch.Tensor:
    """(B,) index of the highest return among the feasible, else of the lowest cost."""
    feasible = cost <= budget
    any_feasible = feasible.any(-1, keepdim=True)
    score = torch.where(any_feasible, torch.where(feasible, ret, torch.full_like(ret, -torch.inf)), -cost)
    return score.argmax(-1)


def _take(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``x[b, idx[b, e]]`` for x (B, P, ...) and idx (B, E) -> (B, E, ...)."""
    shape = idx.shape + x.shape[2:]
    return torch.gather(x, 1, idx.reshape(*idx.shape, *([1] * (x.dim() - 2))).expand(shape))


def _speed_value(cfg: PlannerConfig, obs: torch.Tensor) -> torch.Tensor:
    """``sum_{j<K} gamma^j r_effi(v)`` of the ego speed ``v`` in normalised observations (..., D)."""
    r_effi = efficiency_reward(obs[..., VX] * _VX_SCALE + _VX_OFFSET, cfg.speed_value_range)
    return r_effi * sum(cfg.gamma**j for j in range(cfg.speed_value_steps))


def _rollout(
    dynamics: LatentDynamics,
    state: State,
    open_actions: torch.Tensor,
    expert: torch.Tensor | None,
    *,
    cfg: PlannerConfig,
    generator: torch.Generator,
    obs: torch.Tensor,
    actor: LatentActor | None,
    rule: RuleProposals | None,
    rule_noise: torch.Tensor | None,
    critic: Critic | None,
    lagrange_lambda: float,
    prev_action: torch.Tensor | None = None,
    kernel: PackedRSSM | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Stage II: roll (B, N, H, A) candidates out; closed-loop slots act from their expert.

    Returns the actions actually taken (B, N, H, A), R (B, N) and C (B, N). ``prev_action`` (B, A)
    is ``a_{-1}`` of the comfort term (zeros when None). ``kernel`` is the packed RSSM step
    (:mod:`wmrmoe_ray.core.imagination`) or None (the protocol's ``img_step``, ``predict``).
    """
    B, N, H, A = open_actions.shape
    seq = open_actions.reshape(B * N, H, A)
    rl_idx = rule_idx = None
    rule_mean = torch.empty(0)
    if expert is not None:
        flat = expert.reshape(-1)
        if cfg.use_rl_expert:
            rl_idx = (flat == RL).nonzero().squeeze(-1)
            rl_idx = rl_idx if rl_idx.numel() else None
        if cfg.use_rule_expert:
            rule_idx = (flat == RULE).nonzero().squeeze(-1)
            if rule_idx.numel():
                assert rule is not None and rule_noise is not None
                rule_mean = rule.first_mean(obs).index_select(0, rule_idx // N)
            else:
                rule_idx = None
    loop = _ClosedLoop(rl_idx, rule_idx, rule_mean, actor, rule, rule_noise)
    if kernel is not None:
        taken, ret, cost, alive, last = _packed_steps(
            kernel, state, seq, cfg, generator, loop, prev_action, N
        )
        if cfg.speed_value_steps > 0 or (cfg.terminal_value and critic is not None):
            feat = kernel.features(*last)
    else:
        taken, ret, cost, alive, feat = _reference_steps(
            dynamics, state, seq, cfg, generator, loop, prev_action, N
        )
    if cfg.speed_value_steps > 0:
        gate = alive
        if cfg.speed_value_cost > 0.0:  # no speed value for a plan predicted to cost speed_value_cost
            gate = gate * (1.0 - cost / cfg.speed_value_cost).clamp(min=0.0)
        ret = ret + (cfg.gamma**H) * gate * _speed_value(cfg, dynamics.decode(feat))
    if cfg.terminal_value and critic is not None:
        v_r, v_c = critic(feat)
        ret = ret + (cfg.gamma**H) * alive * (v_r - lagrange_lambda * v_c)
    return taken.reshape(B, N, H, A), ret.reshape(B, N), cost.reshape(B, N)


class _ClosedLoop(NamedTuple):
    """The first iteration's closed-loop candidates: rows acting from the actor or the rule expert."""

    rl_idx: torch.Tensor | None  # rows of the RL expert (None: none)
    rule_idx: torch.Tensor | None  # rows of the rule expert (None: none)
    rule_mean: torch.Tensor  # (n_rule, A) the rule expert's mean at the current step
    actor: LatentActor | None
    rule: RuleProposals | None
    rule_noise: torch.Tensor | None  # (B N, H, A) the rule expert's noise


def _reference_steps(
    dynamics: LatentDynamics,
    state: State,
    seq: torch.Tensor,
    cfg: PlannerConfig,
    generator: torch.Generator,
    loop: _ClosedLoop,
    prev_action: torch.Tensor | None,
    N: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """H steps through the ``LatentDynamics`` protocol from ``state`` (B, ...) with N rows per
    entry: ``(taken, R, C, alive_H, feat_H)``."""
    R, H, A = seq.shape
    dev, dt = seq.device, seq.dtype
    rl_idx, rule_idx, rule_mean, actor, rule, rule_noise = loop
    s = expand_state(state, N)
    feat = dynamics.features(s)
    alive = torch.ones(R, device=dev, dtype=dt)
    ret = torch.zeros_like(alive)
    cost = torch.zeros_like(alive)
    taken = torch.empty(R, H, A, device=dev, dtype=dt)
    comfort = cfg.comfort_weight > 0.0
    if comfort:
        w_comf = torch.tensor(cfg.comfort_action_weights, device=dev, dtype=dt)
        last = (
            torch.zeros(R, A, device=dev, dtype=dt)
            if prev_action is None
            else prev_action.to(dev, dt).repeat_interleave(N, 0)
        )
    for k in range(H):
        a = seq[:, k]
        if rl_idx is not None:
            assert actor is not None
            a = a.index_copy(0, rl_idx, rl_actions(actor, feat.index_select(0, rl_idx), generator))
        if rule_idx is not None:
            assert rule is not None and rule_noise is not None
            if k > 0:
                rule_mean = rule.imagined_mean(dynamics, feat.index_select(0, rule_idx), rule_mean)
            a_rule = (rule_mean + rule.std * rule_noise[rule_idx, k]).clamp(-1.0, 1.0)
            a = a.index_copy(0, rule_idx, a_rule)
        taken[:, k] = a
        if comfort and (cfg.comfort_steps == 0 or k < cfg.comfort_steps):
            ret = ret - cfg.comfort_weight * (cfg.gamma**k) * alive * ((a - last).abs() @ w_comf)
            last = a
        s = _img_step(dynamics, s, a, generator, cfg.imagine_sample)
        feat = dynamics.features(s)
        pred = dynamics.predict(feat)
        ret = ret + (cfg.gamma**k) * alive * pred.reward
        cost = cost + (cfg.gamma_c**k) * alive * pred.cost
        alive = alive * pred.cont
    return taken, ret, cost, alive, feat


def _packed_steps(
    kernel: PackedRSSM,
    state: State,
    seq: torch.Tensor,
    cfg: PlannerConfig,
    generator: torch.Generator,
    loop: _ClosedLoop,
    prev_action: torch.Tensor | None,
    N: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
    """H packed steps from ``state`` (B, ...) with N rows per entry; the returns are summed once at
    the end: ``(taken, R, C, alive_H, (deter_H, index_H))``.

    The same sums as :func:`_reference_steps` (``alive_k = prod_{j<k} cont_j``), in another order.
    """
    R, H, A = seq.shape
    rl_idx, rule_idx, rule_mean, actor, rule, rule_noise = loop
    deter, index, z_in = kernel.start(state, N)

    def feat_of(rows: torch.Tensor) -> torch.Tensor:
        return kernel.features(deter.index_select(0, rows), index.index_select(0, rows))

    dev, dt = seq.device, seq.dtype
    closed_loop = rl_idx is not None or rule_idx is not None
    taken = torch.empty(R, H, A, device=dev, dtype=dt) if closed_loop else seq
    rewards, costs, conts = [], [], []
    for k in range(H):
        a = seq[:, k]
        if rl_idx is not None:
            assert actor is not None
            a = a.index_copy(0, rl_idx, kernel.actor_actions(actor, feat_of(rl_idx), generator))
        if rule_idx is not None:
            assert rule is not None and rule_noise is not None
            if k > 0 and rule.imagined == "decoded":
                rule_mean = kernel.rule_on_decoded(rule.rule, feat_of(rule_idx))
            a_rule = (rule_mean + rule.std * rule_noise[rule_idx, k]).clamp(-1.0, 1.0)
            a = a.index_copy(0, rule_idx, a_rule)
        if closed_loop:
            taken[:, k] = a
        out = kernel.step(deter, z_in, a, generator, cfg.imagine_sample)
        deter, index, z_in = out.deter, out.classes, out.z_in
        rewards.append(out.reward)
        costs.append(out.cost)
        conts.append(out.cont)
    cont = torch.stack(conts, 1)  # (R, H)
    alive = torch.cumprod(torch.cat([torch.ones_like(cont[:, :1]), cont[:, :-1]], 1), 1)  # before step k
    disc = torch.tensor([cfg.gamma**k for k in range(H)], device=dev, dtype=dt)
    disc_c = torch.tensor([cfg.gamma_c**k for k in range(H)], device=dev, dtype=dt)
    ret = (torch.stack(rewards, 1) * alive) @ disc
    cost = (torch.stack(costs, 1) * alive) @ disc_c
    if cfg.comfort_weight > 0.0:
        w_comf = torch.tensor(cfg.comfort_action_weights, device=dev, dtype=dt)
        first = torch.zeros(R, 1, A, device=dev, dtype=dt)
        if prev_action is not None:
            first = prev_action.to(dev, dt).repeat_interleave(N, 0)[:, None]
        change = (taken - torch.cat([first, taken[:, :-1]], 1)).abs() @ w_comf  # (R, H)
        steps = H if cfg.comfort_steps == 0 else min(H, cfg.comfort_steps)
        ret = ret - cfg.comfort_weight * ((change * alive)[:, :steps] @ disc[:steps])
    return taken, ret, cost, alive[:, -1] * cont[:, -1], (deter, index)


class _Roll(NamedTuple):
    """Everything a rollout of candidates shares within one decision (:func:`_rollout`'s fixed
    arguments), so that each stage rolls out with one call."""

    dynamics: LatentDynamics
    state: State
    cfg: PlannerConfig
    generator: torch.Generator
    obs: torch.Tensor
    critic: Critic | None
    lagrange_lambda: float
    prev_action: torch.Tensor | None
    kernel: PackedRSSM | None

    def __call__(
        self,
        x: torch.Tensor,
        expert: torch.Tensor | None = None,
        actor: LatentActor | None = None,
        rule: RuleProposals | None = None,
        rule_noise: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return _rollout(
            self.dynamics,
            self.state,
            x,
            expert,
            cfg=self.cfg,
            generator=self.generator,
            obs=self.obs,
            actor=actor,
            rule=rule,
            rule_noise=rule_noise,
            critic=self.critic,
            lagrange_lambda=self.lagrange_lambda,
            prev_action=self.prev_action,
            kernel=self.kernel,
        )


class _Pool(NamedTuple):
    """Candidates of one iteration (plus the carried elites): flat plans (B, P, H*A), R, C, expert
    labels (B, P)."""

    x: torch.Tensor
    r: torch.Tensor
    c: torch.Tensor
    labels: torch.Tensor


class _Elites(NamedTuple):
    x: torch.Tensor  # (B, E, H*A)
    labels: torch.Tensor  # (B, E)
    carry: _Pool | None  # the elites with their R and C, carried into the next pool
    n_feasible: torch.Tensor  # (B,) feasible among the iteration's N fresh candidates
    fallback: torch.Tensor  # (B,) fewer than E feasible: ranked by cost


def _check_parts(
    cfg: PlannerConfig,
    actor: LatentActor | None,
    rule: RuleExpert | None,
    router: Router | None,
    critic: Critic | None,
    lagrange_lambda: float,
) -> None:
    """Every part a switched-on component needs is there (an absent part is an error, never a
    silent ablation)."""
    if cfg.use_rl_expert and actor is None:
        raise ValueError("planner: use_rl_expert is on but no actor was passed (actor=...), or set it off")
    if cfg.use_rule_expert and rule is None:
        raise ValueError(
            "planner: use_rule_expert is on but no rule expert was passed (rule=...), or set it off"
        )
    if not cfg.uniform_router and router is None:
        raise ValueError("planner: pass router=..., or set uniform_router=True (the 'w/o Router' ablation)")
    if cfg.terminal_value and critic is None:
        raise ValueError("planner: terminal_value is on but no critic was passed (critic=...)")
    if not lagrange_lambda >= 0.0:
        raise ValueError(f"planner: lagrange_lambda must be >= 0, got {lagrange_lambda}")


def _route(
    cfg: PlannerConfig,
    router: Router | None,
    feat0: torch.Tensor,
    memory: PlannerMemory | None,
    enabled: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Stage I: the router's weights from the latent, the memory's summary and ``U_{t-1}``;
    returns ``(weights, budget, g_summary, u_prev)``."""
    B, dev, dt = feat0.shape[0], feat0.device, feat0.dtype
    g_summary = summarize_memory(memory, B, cfg.action_dim, dev, dt)
    u_prev = torch.zeros(B, device=dev, dtype=dt)
    if memory is not None:
        u_prev = torch.where(memory.valid.to(dev), memory.uncertainty_per_dim.to(dev, dt), u_prev)
    if cfg.uniform_router or router is None:
        weights = masked_uniform(B, enabled, dt, cfg.fixed_weights).to(dev)
        min_share = 0.0
    else:
        weights = router(feat0, g_summary, u_prev, enabled)
        min_share = router.cfg.min_share
    return weights, split_budget(weights, cfg.candidates, min_share, enabled), g_summary, u_prev


def _select_elites(fresh: _Pool, carry: _Pool | None, cfg: PlannerConfig) -> tuple[_Pool, _Elites]:
    """Stage III: the constraint check and the elites of the pool (fresh candidates and the carried
    elites): the E best returns among feasible plans, or the E lowest costs where fewer than E are
    feasible. Returns the pool and its elites."""
    N, E = cfg.candidates, cfg.elites
    pool = (
        fresh if carry is None else _Pool(*(torch.cat([a, b], 1) for a, b in zip(fresh, carry, strict=True)))
    )
    feasible = pool.c <= cfg.cost_budget
    n_feasible = feasible[:, :N].sum(-1)  # among this iteration's N fresh candidates (traced)
    enough = feasible.sum(-1) >= E
    score = torch.where(
        enough[:, None], torch.where(feasible, pool.r, torch.full_like(pool.r, -torch.inf)), -pool.c
    )
    top = score.topk(E, dim=-1).indices  # (B, E)
    elite_x, elite_l = _take(pool.x, top), _take(pool.labels, top)
    new_carry = _Pool(elite_x, _take(pool.r, top), _take(pool.c, top), elite_l) if cfg.elite_carry else None
    return pool, _Elites(elite_x, elite_l, new_carry, n_feasible, ~enough)


def _refit(
    elites: _Elites,
    gmm: GMM | None,
    mem_gmm: GMM,
    memory: PlannerMemory | None,
    enabled: torch.Tensor,
    cfg: PlannerConfig,
    generator: torch.Generator,
) -> tuple[GMM, torch.Tensor, torch.Tensor]:
    """Stage IV: EM refit of the M-component GMM on the elites (first iteration: k-means++ or the
    shifted previous GMM; later: the last fit). Returns ``(gmm, comp_label (B, M, K), onehot)``:
    each component's expert shares by lineage."""
    M, E = cfg.n_components, cfg.elites
    var_floor, var_ceil = cfg.min_std**2, cfg.init_std**2
    dev, dt = elites.x.device, elites.x.dtype
    if gmm is None:
        init = init_kmeanspp(elites.x, M, generator=generator, var_floor=var_floor, var_ceil=var_ceil)
        if cfg.use_memory_expert and memory is not None and mem_gmm.n_components == M:
            init = mem_gmm.select(memory.valid.to(dev), init)
    else:
        init = gmm
    gmm, resp = fit_em(
        elites.x, init, iters=cfg.em_iters, var_floor=var_floor, var_ceil=var_ceil, min_mass=0.5 / E
    )
    onehot = F.one_hot(elites.labels, N_EXPERTS).to(dt)  # (B, E, K)
    # smoothing only over enabled experts: an ablated expert never gets a lineage label
    prior = enabled.to(dt) / enabled.sum()
    comp_label = (torch.einsum("bem,bek->bmk", resp, onehot) + 1e-6 * prior) / (resp.sum(1)[..., None] + 1e-6)
    return gmm, comp_label, onehot


def _resample(
    gmm: GMM, comp_label: torch.Tensor, cfg: PlannerConfig, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """Stage II of a later iteration: N plans from the refit GMM (B, N, H, A), their expert labels
    drawn by lineage (B, N)."""
    B, dev = comp_label.shape[0], comp_label.device
    N, H, A = cfg.candidates, cfg.horizon, cfg.action_dim
    pos = torch.arange(N, device=dev).expand(B, N)
    x, comp = gmm_slot_actions(gmm, pos, generator, action_dim=A, correlation=cfg.noise_correlation)
    probs = torch.gather(comp_label, 1, comp[..., None].expand(B, N, N_EXPERTS))
    labels = torch.multinomial(probs.reshape(B * N, N_EXPERTS).to(generator.device), 1, generator=generator)
    return x.reshape(B, N, H, A), labels.reshape(B, N).to(dev)


def _first_proposals(
    cfg: PlannerConfig,
    memory: PlannerMemory | None,
    expert0: torch.Tensor,
    pos0: torch.Tensor,
    feat0: torch.Tensor,
    generator: torch.Generator,
) -> tuple[GMM, torch.Tensor, torch.Tensor]:
    """Stage II of the first iteration: the memory expert's GMM (the previous decision's, shifted
    and perturbed; the prior where there is none), open-loop plans (B*N, H*A) drawn from it for the
    memory slots, and the rule slots' noise (B*N, H, A). Returns ``(mem_gmm, x_mem, rule_noise)``."""
    B, dev, dt = feat0.shape[0], feat0.device, feat0.dtype
    H, A, N, M = cfg.horizon, cfg.action_dim, cfg.candidates, cfg.n_components
    mem_gmm = memory_gmm(
        memory if cfg.use_memory_expert else None,
        batch=B,
        horizon=H,
        action_dim=A,
        components=M,
        init_std=cfg.init_std,
        perturb_std=cfg.memory_perturb_std,
        weight_floor=cfg.memory_weight_floor,
        device=dev,
        dtype=dt,
    )
    pos_mem = torch.where(expert0 == MEMORY, pos0, torch.full_like(pos0, mem_gmm.n_components))
    rho = cfg.noise_correlation
    x_mem, _ = gmm_slot_actions(mem_gmm, pos_mem, generator, action_dim=A, correlation=rho)
    rule_noise = correlate_in_time(standard_normal((B * N, H, A), generator, feat0), rho)
    return mem_gmm, x_mem, rule_noise


def _final_means(gmm: GMM, mem_gmm: GMM, memory: PlannerMemory | None, cfg: PlannerConfig) -> GMM:
    """The final GMM, its means pulled toward the shifted previous ones by ``mean_momentum``
    (components keep their identity across decisions: the EM is warm-started from ``mem_gmm``)."""
    M = cfg.n_components
    if cfg.mean_momentum > 0.0 and cfg.use_memory_expert and memory is not None and mem_gmm.n_components == M:
        mom = cfg.mean_momentum
        pulled = (1.0 - mom) * gmm.means + mom * mem_gmm.means
        valid = memory.valid.to(gmm.means.device)[:, None, None]
        gmm = GMM(gmm.weights, torch.where(valid, pulled, gmm.means), gmm.variances)
    return gmm


def _rescore(
    roll: _Roll, x: torch.Tensor, cfg: PlannerConfig
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The candidates ``x`` (B, K, H*A) rolled out ``rescore_samples`` times each (open loop, fresh
    latent samples from the decision's generator): ``x``, the mean return (B, K) and the mean or max
    cost (B, K) over the samples. One rollout call for all B x S x K sequences."""
    B, K, _ = x.shape
    S, H, A = cfg.rescore_samples, cfg.horizon, cfg.action_dim
    _, r, c = roll(x[:, None].expand(B, S, K, H * A).reshape(B, S * K, H, A))
    r, c = r.reshape(B, S, K), c.reshape(B, S, K)
    return x, r.mean(1), (c.amax(1) if cfg.rescore_cost == "max" else c.mean(1))


def _choose(
    cand_r: torch.Tensor, cand_c: torch.Tensor, n_pool: int, gmm: GMM, cfg: PlannerConfig
) -> torch.Tensor:
    """Receding horizon: the index (B,) into the candidates (the pool, then the GMM's means from
    ``n_pool`` on) of the executed plan: the best feasible (lowest-cost fallback), CEM's final mean
    (``plain_cem``) or the heaviest component's mean (``execute = top_component``)."""
    if cfg.plain_cem:  # CEM executes its final mean, evaluated or not
        return torch.full((cand_r.shape[0],), n_pool, dtype=torch.long, device=cand_r.device)
    if cfg.execute == "top_component":
        return n_pool + gmm.weights.argmax(-1)
    return _best_index(cand_r, cand_c, cfg.cost_budget)


@torch.no_grad()
def plan(
    dynamics: LatentDynamics,
    state: State,
    obs: torch.Tensor,
    cfg: PlannerConfig,
    *,
    generator: torch.Generator,
    actor: LatentActor | None = None,
    rule: RuleExpert | None = None,
    router: Router | None = None,
    memory: PlannerMemory | None = None,
    lagrange_lambda: float = 0.0,
    critic: Critic | None = None,
    prev_action: torch.Tensor | None = None,
) -> PlanResult:
    """One GMM-CCEM decision for B envs (module docstring), in stages: route (I), propose and roll
    out (II), constraint check and elites (III), refit (IV), then execute the chosen plan's first
    action. Longer than 60 lines for its arguments, documented here, and the trace it returns
    field by field; each stage is a function of its own.

    Args:
        dynamics: the world model (:class:`LatentDynamics`).
        state: current latent state, every tensor ``(B, ...)`` (the posterior after ``o_t``).
        obs: ``(B, D)`` the real normalised observation ``o_t`` (the rule expert's first step).
        cfg: planner settings (ablation switches included).
        generator: all randomness is drawn from it (and passed to ``img_step`` if it takes one).
        actor: the long-term expert's policy; required when ``cfg.use_rl_expert``.
        rule: the IDM-MOBIL expert; required when ``cfg.use_rule_expert``.
        router: the gating network; required unless ``cfg.uniform_router``.
        memory: the previous decision's :class:`PlannerMemory` (None or invalid entries: prior).
        lagrange_lambda: lambda >= 0 (terminal value and advantage; module docstring).
        critic: ``feat -> (v_r, v_c)``; required when ``cfg.terminal_value``.
        prev_action: ``(B, A)`` the action executed before ``o_t`` (the comfort term's ``a_{-1}``;
            zeros when None).
    """
    _check_parts(cfg, actor, rule, router, critic, lagrange_lambda)
    feat0 = dynamics.features(state)
    B = feat0.shape[0]
    assert obs.shape[0] == B, f"obs batch {obs.shape[0]} != state batch {B}"
    H, A, N, E, M = cfg.horizon, cfg.action_dim, cfg.candidates, cfg.elites, cfg.n_components
    dev = feat0.device
    enabled = cfg.enabled(dev)
    kernel = kernel_for(dynamics, cfg.kernel)
    roll = _Roll(dynamics, state, cfg, generator, obs, critic, lagrange_lambda, prev_action, kernel)

    # Stage I: router weights -> candidate split
    weights, budget, g_summary, u_prev = _route(cfg, router, feat0, memory, enabled)
    expert0, pos0 = slot_experts(budget)

    # Stage II (first iteration): proposals from the experts' mixture, rolled out
    mem_gmm, x_mem, rule_noise = _first_proposals(cfg, memory, expert0, pos0, feat0, generator)
    rule_prop = RuleProposals(rule, cfg.rule_imagined) if (cfg.use_rule_expert and rule is not None) else None
    acts, ret, cost = roll(x_mem.reshape(B, N, H, A), expert0, actor, rule_prop, rule_noise)
    labels = expert0
    first_acts, first_ret, first_cost = acts[:, :, 0], ret, cost
    carry: _Pool | None = None
    gmm: GMM | None = None
    comp_label = torch.empty(0)  # (B, M, K) expert shares per GMM component (lineage)
    fallback_iters = torch.zeros(B, dtype=torch.long, device=dev)

    for it in range(cfg.iterations):
        if it > 0:  # Stage II (later iterations): sample the refit GMM, labels by lineage
            assert gmm is not None
            x, labels = _resample(gmm, comp_label, cfg, generator)
            acts, ret, cost = roll(x)
        pool, elites = _select_elites(_Pool(acts.reshape(B, N, H * A), ret, cost, labels), carry, cfg)  # III
        carry = elites.carry
        fallback_iters = fallback_iters + elites.fallback.long()
        gmm, comp_label, onehot = _refit(elites, gmm, mem_gmm, memory, enabled, cfg, generator)  # IV

    # receding horizon: evaluate the final GMM's means, pick the plan, U_t
    assert gmm is not None
    gmm = _final_means(gmm, mem_gmm, memory, cfg)
    mean_x = gmm.means.clamp(-1.0, 1.0)  # (B, M, D)
    if cfg.rescore_samples:  # the choice among the final elites and means, judged on fresh samples
        cand_x, cand_r, cand_c = _rescore(roll, torch.cat([elites.x, mean_x], 1), cfg)
    else:
        _, mean_r, mean_c = roll(mean_x.reshape(B, M, H, A))
        cand_x = torch.cat([pool.x, mean_x], 1)
        cand_r, cand_c = torch.cat([pool.r, mean_r], 1), torch.cat([pool.c, mean_c], 1)
    chosen = _choose(cand_r, cand_c, cand_x.shape[1] - M, gmm, cfg)
    rows = torch.arange(B, device=dev)
    plan_seq = cand_x[rows, chosen].reshape(B, H, A)
    plan_r, plan_c = cand_r[rows, chosen], cand_c[rows, chosen]
    uncertainty = entropy_kl(gmm)
    j_first = first_ret - lagrange_lambda * first_cost
    advantage = (plan_r - lagrange_lambda * plan_c) - j_first.mean(-1)
    new_memory = PlannerMemory(gmm, uncertainty, torch.ones(B, dtype=torch.bool, device=dev), H, A)
    trace = PlanTrace(
        router_weights=weights,
        budget=budget,
        g_summary=g_summary,
        u_prev=u_prev,
        uncertainty=uncertainty,
        uncertainty_per_dim=uncertainty / (H * A),
        elite_expert=elites.labels,
        elite_share=onehot.mean(1),
        elite_first_actions=elites.x.reshape(B, E, H, A)[:, :, 0],
        feasible_count=elites.n_feasible,
        fallback=elites.fallback,
        fallback_iterations=fallback_iters,
        gmm_weights=gmm.weights,
        gmm_means=gmm.means.reshape(B, M, H, A),
        gmm_stds=gmm.variances.sqrt().reshape(B, M, H, A),
        candidate_first_actions=first_acts,
        candidate_expert=expert0,
        candidate_return=first_ret,
        candidate_cost=first_cost,
        plan_return=plan_r,
        plan_cost=plan_c,
        plan_feasible=plan_c <= cfg.cost_budget,
        advantage=advantage,
        plan=plan_seq,
    )
    return PlanResult(plan_seq[:, 0], new_memory, trace)  # receding horizon: the first action, as it is
