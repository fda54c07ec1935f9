"""The three experts' candidate proposals for GMM-CCEM (paper Sec. III-B, eq. mixture_dist).

Expert index ``k`` (``K = 3``), used by the router, the planner's traces and the distillation:

- ``RL = 0``: the long-term learned expert, a :class:`~wmrmoe_ray.core.protocols.LatentActor`
  rolled through the world model (closed loop: ``a_k ~ pi_L(. | s_k)`` at every imagined state);
- ``MEMORY = 1``: the short-term memory expert, the previous decision's final GMM shifted by one
  step and perturbed (:func:`memory_gmm`), sampled open loop;
- ``RULE = 2``: the rule-based safety expert ``pi_R(a | o) = N(g_IDM-MOBIL(o), Sigma_eps)``
  (eq. pi_R) on the real observation at the first step and on the decoder's reconstruction of each
  imagined state after it (DESIGN sec. 4), closed loop.

Memory expert, decisions where the paper is silent (docs/PLANNER.md):

- shift: the mean of step ``k`` becomes the mean of step ``k - 1``; the new last step repeats the
  old last mean, with the prior's variance ``init_std^2`` (nothing was planned for it);
- perturbation ("minor stochastic perturbations"): every variance is inflated by
  ``perturb_std^2`` (capped at ``init_std^2``) and the weights are mixed with the uniform
  distribution, ``pi' = (1 - weight_floor) pi + weight_floor / M``, so no mode of the previous
  plan is lost between decisions; the component means themselves are also proposed as candidates
  (the shifted warm start of SafeDreamer and TD-MPC2);
- no previous decision (episode start, or ``valid`` false): the zero-mean prior
  ``N(0, init_std^2 I)``, the standard CEM initialisation.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from wmrmoe_ray.core.gmm import GMM, sample_components, standard_normal
from wmrmoe_ray.core.protocols import LatentActor, LatentDynamics
from wmrmoe_ray.core.rule_expert import RuleExpert

RL, MEMORY, RULE = 0, 1, 2
EXPERT_NAMES = ("rl", "memory", "rule")
N_EXPERTS = len(EXPERT_NAMES)
K_SAFE = RULE  # k_safe of eq. target_rectification


@dataclass(frozen=True)
class PlannerMemory:
    """What a decision leaves for the next one: its final GMM and uncertainty (per env).

    ``gmm`` is over flattened ``(H, A)`` sequences, step-major (``d = k * A + a``). ``valid`` is
    false for envs with no previous decision (episode start); :meth:`reset` sets it.
    """

    gmm: GMM  # (B, M, H * A)
    uncertainty: torch.Tensor  # (B,) U_t [nats], eq. U_t
    valid: torch.Tensor  # (B,) bool
    horizon: int  # H
    action_dim: int  # A

    @property
    def batch(self) -> int:
        return int(self.valid.shape[0])

    @property
    def uncertainty_per_dim(self) -> torch.Tensor:
        """``U_t / (H * A)`` [nats per action dimension]: comparable across horizons."""
        return self.uncertainty / (self.horizon * self.action_dim)

    @staticmethod
    def initial(
        batch: int,
        horizon: int,
        action_dim: int,
        components: int,
        init_std: float,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
    ) -> PlannerMemory:
        """Memory before the first decision: every entry invalid (the prior is used)."""
        gmm = prior_gmm(batch, components, horizon * action_dim, init_std, device, dtype)
        zeros = torch.zeros(batch, device=device, dtype=dtype)
        return PlannerMemory(
            gmm, zeros, torch.zeros(batch, dtype=torch.bool, device=device), horizon, action_dim
        )

    def reset(self, mask: torch.Tensor) -> PlannerMemory:
        """Invalidate the entries where ``mask`` (B,) is true (their episodes just started)."""
        return PlannerMemory(
            self.gmm,
            torch.where(mask, torch.zeros_like(self.uncertainty), self.uncertainty),
            self.valid & ~mask,
            self.horizon,
            self.action_dim,
        )

    def as_dict(self) -> dict[str, torch.Tensor]:
        """Plain tensors (for an RLModule's state): means and stds as ``(B, M, H, A)``."""
        B, M, _ = self.gmm.means.shape
        shape = (B, M, self.horizon, self.action_dim)
        return {
            "gmm_weights": self.gmm.weights,
            "gmm_means": self.gmm.means.reshape(shape),
            "gmm_variances": self.gmm.variances.reshape(shape),
            "uncertainty": self.uncertainty,
            "valid": self.valid,
        }

    @staticmethod
    def from_dict(d: dict[str, torch.Tensor]) -> PlannerMemory:
        B, M, H, A = d["gmm_means"].shape
        gmm = GMM(
            d["gmm_weights"], d["gmm_means"].reshape(B, M, H * A), d["gmm_variances"].reshape(B, M, H * A)
        )
        return PlannerMemory(gmm, d["uncertainty"], d["valid"].bool(), H, A)


def prior_gmm(
    batch: int,
    components: int,
    dim: int,
    init_std: float,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
) -> GMM:
    """``N(0, init_std^2 I)`` written as an M-component GMM (all components equal)."""
    return GMM(
        torch.full((batch, components), 1.0 / components, device=device, dtype=dtype),
        torch.zeros(batch, components, dim, device=device, dtype=dtype),
        torch.full((batch, components, dim), init_std**2, device=device, dtype=dtype),
    )


def memory_gmm(
    memory: PlannerMemory | None,
    *,
    batch: int,
    horizon: int,
    action_dim: int,
    components: int,
    init_std: float,
    perturb_std: float,
    weight_floor: float,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
) -> GMM:
    """The memory expert's proposal: the previous GMM shifted one step and perturbed (module doc).

    Entries without a valid memory (and every entry when ``memory`` is None) get the prior.
    """
    D = horizon * action_dim
    prior = prior_gmm(
        batch, components if memory is None else memory.gmm.n_components, D, init_std, device, dtype
    )
    if memory is None:
        return prior
    if memory.horizon != horizon or memory.action_dim != action_dim:
        raise ValueError(
            f"planner memory is for H={memory.horizon}, A={memory.action_dim} but the planner runs "
            f"H={horizon}, A={action_dim}; start from PlannerMemory.initial(...) after changing the horizon"
        )
    if memory.batch != batch:
        raise ValueError(f"planner memory holds {memory.batch} envs, the observation batch {batch}")
    g = memory.gmm.to(device, dtype)
    B, M, _ = g.means.shape
    mu = g.means.reshape(B, M, horizon, action_dim)
    var = g.variances.reshape(B, M, horizon, action_dim)
    mu = torch.cat([mu[:, :, 1:], mu[:, :, -1:]], dim=2)
    var = torch.cat([var[:, :, 1:], torch.full_like(var[:, :, -1:], init_std**2)], dim=2)
    var = (var + perturb_std**2).clamp(max=init_std**2)
    w = (1.0 - weight_floor) * g.weights + weight_floor / M
    shifted = GMM(w, mu.reshape(B, M, D), var.reshape(B, M, D))
    return shifted.select(memory.valid.to(device), prior)


def correlate_in_time(z: torch.Tensor, rho: float) -> torch.Tensor:
    """AR(1) noise along the horizon from standard normals ``z`` (..., H, A).

    ``e_0 = z_0``, ``e_k = rho e_{k-1} + sqrt(1 - rho^2) z_k``: every ``e_k`` is still standard
    normal (so a GMM's per-step std is kept) and ``corr(e_j, e_k) = rho^|j - k|``. Smooth candidate
    sequences instead of white noise (the colored noise of iCEM, Pinneri et al. 2020, with an
    exponential instead of a power-law spectrum); ``rho = 0`` returns ``z`` unchanged.
    """
    if rho == 0.0:
        return z
    H = z.shape[-2]
    k = torch.arange(H, device=z.device)
    lag = k[:, None] - k[None, :]
    coef = torch.tril(rho ** lag.clamp(min=0).to(z.dtype))  # rho^(k - j) for j <= k
    coef[:, 1:] = coef[:, 1:] * (1.0 - rho * rho) ** 0.5  # innovations after the first step
    return torch.einsum("kj,...ja->...ka", coef, z)


def gmm_slot_actions(
    gmm: GMM, pos: torch.Tensor, generator: torch.Generator, *, action_dim: int, correlation: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sequences for N candidate slots drawn from ``gmm`` (B, M, D), clipped to [-1, 1].

    ``pos`` (B, N) is each slot's position within this GMM's share: slots ``0..M-1`` are the
    component means themselves (deterministic candidates: the warm start), later ones are samples.
    Returns ``(x (B, N, D), component (B, N))``. Every slot draws its random numbers (the unused
    ones too), so one expert's share does not shift another's random stream. ``D = H * action_dim``
    (step major); ``correlation`` > 0 makes each sample's noise AR(1) along the horizon
    (:func:`correlate_in_time`).
    """
    B, M, D = gmm.means.shape
    N = pos.shape[1]
    drawn = torch.multinomial(gmm.weights.to(generator.device), N, replacement=True, generator=generator)
    drawn = drawn.to(pos.device)
    z = standard_normal((B, N, D), generator, gmm.means)
    z = correlate_in_time(z.reshape(B, N, D // action_dim, action_dim), correlation).reshape(B, N, D)
    is_mean = pos < M
    comp = torch.where(is_mean, pos.clamp(max=M - 1), drawn)
    z = torch.where(is_mean[..., None], torch.zeros_like(z), z)
    return sample_components(gmm, comp, z).clamp(-1.0, 1.0), comp


class RuleProposals:
    """``pi_R`` (eq. pi_R) applied to the real observation (first step) and decoded imagined ones.

    ``imagined="decoded"`` applies IDM-MOBIL to ``dynamics.decode(feat)`` at every imagined step
    (DESIGN sec. 4); ``"hold"`` repeats the first step's rule action (a cheaper approximation).
    """

    def __init__(self, rule: RuleExpert, imagined: str = "decoded") -> None:
        if imagined not in ("decoded", "hold"):
            raise ValueError(f"imagined={imagined!r}; choose 'decoded' or 'hold'")
        self.rule = rule
        self.imagined = imagined

    @property
    def std(self) -> float:
        return self.rule.cfg.std  # Sigma_eps of eq. pi_R

    def first_mean(self, obs: torch.Tensor) -> torch.Tensor:
        """``g(o_t)`` on the real observation (B, D) -> (B, A)."""
        return self.rule(obs).to(obs.dtype)

    def imagined_mean(self, dynamics: LatentDynamics, feat: torch.Tensor, last: torch.Tensor) -> torch.Tensor:
        """``g(decode(s_k))`` for imagined features (n, F) -> (n, A); ``last`` is the previous mean."""
        if self.imagined == "hold":
            return last
        return self.rule(dynamics.decode(feat)).to(feat.dtype)


def rl_actions(actor: LatentActor, feat: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """``a ~ pi_L(. | s)`` for features (n, F) -> (n, A), clipped to [-1, 1]."""
    return actor.sample(feat, generator=generator).clamp(-1.0, 1.0)
