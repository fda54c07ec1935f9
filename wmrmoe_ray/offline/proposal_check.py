"""Why does an expert earn elites or not? Its proposals' return and cost in the world model.

``python -m wmrmoe_ray.offline.proposal_check --policy RUN_OR_CHECKPOINT [--density medium]
[--episodes 4] [--seed-bank 1] [--stride 5] [--candidates 64]``

The checkpoint drives ``--episodes`` evaluation episodes (the method alone, as ``wmrmoe eval``
does). At every ``--stride``-th step its posterior, observation and previous action are kept; from
each kept state ``--candidates`` proposals of the RL expert are rolled out in the checkpoint's
world model over the planner's horizon, as the planner's first iteration rolls them out (closed
loop, :func:`wmrmoe_ray.core.planner._rollout`), in three variants of drawing the actor's action:

- ``sample``: a fresh draw of the actor's Gaussian at every imagined step (what the planner does);
- ``mode``: the actor's mean action at every step (no draw);
- ``ar0.9``: the same Gaussian, its noise AR(1) along the horizon with step correlation 0.9 (the
  planner's ``noise_correlation`` applied to the actor).

and, beside them, the memory expert's and the rule expert's proposals of the same decision (the
planner's own first iteration). Prints, per variant, the mean predicted return R, cost C and the
share with C <= d_H, and the actor's mean pre-squash std. Then :func:`weave_check` (does the
model price weaving as the env does, from the same states) and :func:`actor_alone` (the RL expert
driving by itself). No Ray.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch


class _ModeActor:
    def __init__(self, actor: Any) -> None:
        self.actor = actor

    def sample(self, feat: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        return self.actor.mode(feat)


class _CorrelatedActor:
    """The actor's tanh-Gaussian with AR(1) noise along one rollout (call :meth:`reset` first)."""

    def __init__(self, actor: Any, rho: float) -> None:
        self.actor, self.rho, self.eps = actor, rho, None

    def reset(self) -> None:
        self.eps = None

    def sample(self, feat: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        mean, std = self.actor.params(feat)
        fresh = torch.randn(mean.shape, generator=generator, dtype=mean.dtype)
        self.eps = fresh if self.eps is None else self.rho * self.eps + math.sqrt(1 - self.rho**2) * fresh
        return torch.tanh(mean + std * self.eps)


def collect_states(policy: Any, cfg: Any, seeds: Sequence[int], stride: int) -> list[dict[str, Any]]:
    """Drive the episodes in lockstep; every ``stride``-th step keep (latent state, obs, prev action)."""
    from wmrmoe_ray.envs.highway_cmdp import HighwayCMDPEnv

    envs = [HighwayCMDPEnv(cfg) for _ in seeds]
    first = [env.reset(seed=s) for env, s in zip(envs, seeds, strict=True)]
    policy.reset(seeds=list(seeds), infos=[i for _, i in first])
    obs = np.stack([o for o, _ in first])
    live = np.ones(len(seeds), dtype=bool)
    kept: list[dict[str, Any]] = []
    t = 0
    while live.any():
        prev = policy._state["prev_action"].clone()
        action = policy.act(obs, live)
        if t % stride == 0:
            for i in np.flatnonzero(live):
                kept.append(
                    {
                        "deter": policy._state["deter"][i : i + 1].clone(),
                        "stoch": policy._state["stoch"][i : i + 1].clone(),
                        "obs": torch.tensor(obs[i : i + 1], dtype=torch.float32),  # a copy: obs is reused
                        "prev_action": prev[i : i + 1],
                    }
                )
        for i in np.flatnonzero(live):
            o, _, term, trunc, _ = envs[i].step(action[i])
            obs[i] = o
            live[i] = not (term or trunc)
        t += 1
    return kept


def proposal_table(
    policy_dir: str, density: str = "medium", episodes: int = 4, seed_bank: int = 1, stride: int = 5,
    candidates: int = 64, seed: int = 0, env: dict[str, Any] | None = None,
) -> list[dict[str, Any]]:  # fmt: skip
    """One row per variant: states, mean R, mean C, share within d_H (and the actor's std)."""
    from wmrmoe_ray.core.experts import RL, RULE
    from wmrmoe_ray.core.imagination import kernel_for
    from wmrmoe_ray.core.planner import _rollout, plan
    from wmrmoe_ray.envs.config import CMDPConfig
    from wmrmoe_ray.eval.checkpoint_policy import CheckpointBatchPolicy
    from wmrmoe_ray.eval.seeds import eval_seeds

    env_cfg = CMDPConfig.from_dict({**(env or {}), "density": density})
    policy = CheckpointBatchPolicy(policy_dir, env_cfg, {})
    agent, pc, lam = policy.agent, policy.agent.cfg.planner, policy.lagrange_lambda
    wm, actor = agent.parts.world_model, agent.parts.expert.actor
    states = collect_states(policy, env_cfg, eval_seeds(episodes, seed_bank), stride)
    kernel = kernel_for(wm, pc.kernel)
    gen = torch.Generator().manual_seed(seed)
    N, H, A = candidates, pc.horizon, pc.action_dim
    variants: dict[str, Any] = {
        "sample": actor,
        "mode": _ModeActor(actor),
        "ar0.9": _CorrelatedActor(actor, 0.9),
    }
    sums: dict[str, list[np.ndarray]] = {name: [] for name in [*variants, "memory (plan)", "rule (plan)"]}
    stds = []
    with torch.no_grad():
        for s in states:
            latent = {"deter": s["deter"], "stoch": s["stoch"]}
            stds.append(float(actor.params(wm.features(latent))[1].mean()))
            expert = torch.full((1, N), RL, dtype=torch.long)
            for name, act in variants.items():
                if hasattr(act, "reset"):
                    act.reset()
                _, r, c = _rollout(
                    wm, latent, torch.zeros(1, N, H, A), expert, cfg=pc, generator=gen, obs=s["obs"],
                    actor=act, rule=None, rule_noise=None, critic=None, lagrange_lambda=lam,
                    prev_action=s["prev_action"], kernel=kernel,
                )  # fmt: skip
                sums[name].append(np.stack([r[0].numpy(), c[0].numpy()], 1))
            tr = plan(
                wm, latent, s["obs"], pc, generator=gen, actor=actor, rule=agent.parts.rule,
                router=agent.parts.router, lagrange_lambda=lam, prev_action=s["prev_action"],
            ).trace  # fmt: skip
            for name, k in (("memory (plan)", 1), ("rule (plan)", RULE)):
                sel = tr.candidate_expert[0] == k
                if sel.any():
                    rc = torch.stack([tr.candidate_return[0][sel], tr.candidate_cost[0][sel]], 1)
                    sums[name].append(rc.numpy())
    rows = []
    for name, parts in sums.items():
        rc = np.concatenate(parts) if parts else np.zeros((0, 2))
        rows.append(
            {
                "proposals": name,
                "states": len(states),
                "candidates": len(rc),
                "R": float(rc[:, 0].mean()) if len(rc) else math.nan,
                "C": float(rc[:, 1].mean()) if len(rc) else math.nan,
                "feasible": float((rc[:, 1] <= pc.cost_budget).mean()) if len(rc) else math.nan,
            }
        )
    rows[0]["actor_std"] = float(np.mean(stds))
    return rows


def actor_alone(
    policy_dir: str,
    density: str = "medium",
    episodes: int = 4,
    seed_bank: int = 1,
    env: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The RL expert driving by itself: its mean action on the filtered posterior every step (no
    planner). Returns crashes, departures, mean episode length, speed and the actor's mean action."""
    from wmrmoe_ray.envs.config import CMDPConfig
    from wmrmoe_ray.envs.highway_cmdp import HighwayCMDPEnv
    from wmrmoe_ray.eval.checkpoint_policy import CheckpointBatchPolicy
    from wmrmoe_ray.eval.seeds import eval_seeds

    env_cfg = CMDPConfig.from_dict({**(env or {}), "density": density})
    agent = CheckpointBatchPolicy(policy_dir, env_cfg, {}).agent
    wm, actor = agent.parts.world_model, agent.parts.expert.actor
    out: dict[str, Any] = {"episodes": episodes, "crashes": 0, "departures": 0, "steps": [], "speed": []}
    actions = []
    for seed in eval_seeds(episodes, seed_bank):
        env = HighwayCMDPEnv(env_cfg)
        obs, _ = env.reset(seed=seed)
        latent, prev, first = wm.initial_state(1), torch.zeros(1, 2), torch.ones(1)
        gen = torch.Generator().manual_seed(seed)  # the posterior's samples: repeatable per episode
        done, t = False, 0
        while not done:
            with torch.no_grad():
                o = torch.tensor(obs[None], dtype=torch.float32)
                latent, _ = wm.obs_step(latent, prev, o, first, generator=gen)
                prev = actor.mode(wm.features(latent)).clamp(-1.0, 1.0)
            actions.append(prev[0].numpy())
            obs, _, term, trunc, info = env.step(prev[0].numpy().astype(np.float64))
            out["speed"].append(float(info.get("speed", 0.0)))
            first, done, t = torch.zeros(1), term or trunc, t + 1
        out["crashes"] += int(bool(info.get("crashed")))
        out["departures"] += int(bool(info.get("offroad")))
        out["steps"].append(t)
    a = np.asarray(actions)
    out.update(
        mean_steps=float(np.mean(out["steps"])), mean_speed=float(np.mean(out["speed"])),
        mean_action=a.mean(0).round(3).tolist(), mean_abs_action=np.abs(a).mean(0).round(3).tolist(),
    )  # fmt: skip
    return out


WEAVES = (0.0, 0.3, 1.0)  # steering amplitude of the weave_check sequences (alternating sign)


def weave_check(
    policy_dir: str, density: str = "medium", episodes: int = 8, seed_bank: int = 1, lead: int = 20,
    env: dict[str, Any] | None = None,
) -> list[dict[str, Any]]:  # fmt: skip
    """Does the world model price weaving as the env does? From the same states (IDM-MOBIL drives
    ``lead`` steps while the checkpoint's world model filters its posterior), the planner's
    horizon of steering alternating +-amp (acceleration 0) is rolled out in the model (16 latent
    samples) and executed in the env; one row per amplitude: predicted and realised mean R and C,
    and the realised episodes that ended (collision or departure) within the horizon."""
    from wmrmoe_ray.core.imagination import kernel_for
    from wmrmoe_ray.core.planner import _rollout
    from wmrmoe_ray.envs.config import CMDPConfig
    from wmrmoe_ray.envs.highway_cmdp import HighwayCMDPEnv
    from wmrmoe_ray.eval.checkpoint_policy import CheckpointBatchPolicy
    from wmrmoe_ray.eval.seeds import eval_seeds

    env_cfg = CMDPConfig.from_dict({**(env or {}), "density": density})
    agent = CheckpointBatchPolicy(policy_dir, env_cfg, {}).agent
    wm, pc, rule = agent.parts.world_model, agent.cfg.planner, agent.parts.rule
    H, kernel, gen = pc.horizon, kernel_for(wm, pc.kernel), torch.Generator().manual_seed(0)
    sums = {amp: {"R": [], "C": [], "R_env": [], "C_env": [], "ended": 0} for amp in WEAVES}
    for seed in eval_seeds(episodes, seed_bank):
        for amp in WEAVES:
            e = HighwayCMDPEnv(env_cfg)
            obs, _ = e.reset(seed=seed)
            latent, prev, first, alive = wm.initial_state(1), torch.zeros(1, 2), torch.ones(1), True
            for _ in range(lead):  # the same lead-in for every amplitude (the env is deterministic)
                with torch.no_grad():
                    o = torch.tensor(obs[None], dtype=torch.float32)
                    latent, _ = wm.obs_step(latent, prev, o, first, generator=gen)
                    prev = rule(o).clamp(-1.0, 1.0)
                obs, _, term, trunc, _ = e.step(prev[0].numpy().astype(np.float64))
                first, alive = torch.zeros(1), not (term or trunc)
                if not alive:
                    break
            if not alive:
                continue
            with torch.no_grad():
                o = torch.tensor(obs[None], dtype=torch.float32)
                latent, _ = wm.obs_step(latent, prev, o, first, generator=gen)
            steer = amp * (-1.0) ** torch.arange(H, dtype=torch.float32)
            seq = torch.stack([torch.zeros(H), steer], 1)
            with torch.no_grad():
                _, r, c = _rollout(
                    wm, latent, seq.expand(1, 16, H, 2).clone(), None, cfg=pc, generator=gen, obs=o,
                    actor=None, rule=None, rule_noise=None, critic=None, lagrange_lambda=0.0,
                    prev_action=prev, kernel=kernel,
                )  # fmt: skip
            r_env = c_env = 0.0
            for k in range(H):
                obs, rew, term, trunc, info = e.step(seq[k].numpy().astype(np.float64))
                r_env, c_env = r_env + (pc.gamma**k) * rew, c_env + (pc.gamma_c**k) * info["cost"]
                if term or trunc:
                    sums[amp]["ended"] += int(bool(term))
                    break
            for key, v in (("R", r.mean()), ("C", c.mean()), ("R_env", r_env), ("C_env", c_env)):
                sums[amp][key].append(float(v))
    return [
        {"steer_amplitude": amp, "states": len(v["R"]), "ended": v["ended"],
         **{k: float(np.mean(v[k])) if v[k] else math.nan for k in ("R", "C", "R_env", "C_env")}}
        for amp, v in sums.items()
    ]  # fmt: skip


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m wmrmoe_ray.offline.proposal_check", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--policy", required=True)
    p.add_argument("--density", default="medium")
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--seed-bank", type=int, default=1)
    p.add_argument("--stride", type=int, default=5)
    p.add_argument("--candidates", type=int, default=64)
    a = p.parse_args(argv)
    if a.episodes < 1 or a.stride < 1 or a.candidates < 1:
        p.error("--episodes, --stride and --candidates must be >= 1")
    rows = proposal_table(a.policy, a.density, a.episodes, a.seed_bank, a.stride, a.candidates)
    print("| proposals | states | candidates | mean R | mean C | share C <= d_H |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['proposals']} | {r['states']} | {r['candidates']} | {r['R']:.2f} | {r['C']:.2f} | "
            f"{r['feasible']:.2f} |"
        )
    print(f"actor's mean pre-squash std on these states: {rows[0]['actor_std']:.3f}")
    print(
        "\n| steer +-amp alternating, accel 0 | states | model R | env R | model C | env C | ended in env |"
    )
    print("|---|---|---|---|---|---|---|")
    for w in weave_check(a.policy, a.density, 2 * a.episodes, a.seed_bank):
        print(
            f"| {w['steer_amplitude']:.1f} | {w['states']} | {w['R']:.2f} | {w['R_env']:.2f} | "
            f"{w['C']:.2f} | {w['C_env']:.2f} | {w['ended']} |"
        )
    alone = actor_alone(a.policy, a.density, a.episodes, a.seed_bank)
    print(
        f"the RL expert alone (its mean action, no planner), {alone['episodes']} episodes: "
        f"{alone['crashes']} crashes, {alone['departures']} departures, mean length "
        f"{alone['mean_steps']:.0f} steps, mean speed {alone['mean_speed']:.1f} m/s, mean action "
        f"(accel, steer) {alone['mean_action']}, mean |action| {alone['mean_abs_action']}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
