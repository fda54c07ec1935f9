"""Record a trained checkpoint's decisions in full, for the mechanism figures (``wmrmoe report plans``).

``wmrmoe record plans --policy RUN_OR_CHECKPOINT --out DIR [--density medium]
[--episodes 4] [--seed-bank 1] [--seed 0]``

Runs the checkpoint's planner (the same :class:`~wmrmoe_ray.core.agent.Agent` step and evaluation
seeds as ``wmrmoe eval``; one process, no Ray) and writes, for every decision of every episode:

- the planner's whole :class:`~wmrmoe_ray.core.planner.PlanTrace`: the router weights, ``U_t``, the
  first-iteration candidates' first actions with their expert, predicted return and cost, the final
  elites' first actions and experts, the final GMM (weights, means, stds over the horizon), the
  executed plan, its cost and whether the fallback was taken;
- the real observation, the executed action and the realised reward and cost;
- a **one-Gaussian CEM shadow** on the same state: the method's planner with ``plain_cem`` (one
  Gaussian, its final mean executed) run on the same posterior, observation, previous action and
  lambda, with its own memory chain and its own random stream, so the acting planner's draws and
  the episode are the same as without it. Its executed action and final Gaussian are recorded;
- the world model's **open-loop prediction** from that step's posterior along the actions actually
  executed over the next ``H`` steps (the planner's ``imagine_sample`` setting, a generator seeded per
  episode): the decoded observations and the predicted per-step cost, beside which the real future
  lies in the same file (entries past the episode's end are NaN); and the posterior's own decoding
  (the reconstruction of the observation, the floor of the prediction error).

``DIR/plans.npz`` holds one row per decision (``episode``, ``t`` index them); ``DIR/meta.json`` the
policy, its planner settings, the seeds and each episode's outcome. Sizes: about 20 kB per decision
at N = 512 (float16 candidates), so 4 episodes are about 15 MB.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

PLANS_FILE = "plans.npz"
META_FILE = "meta.json"


def _np(x: torch.Tensor, dtype: Any = np.float32) -> np.ndarray:
    return x.detach().cpu().numpy().astype(dtype)


class _CEMShadow:
    """The one-Gaussian CEM planner on the acting planner's states (its own memory and RNG)."""

    def __init__(self, agent: Any, seed: int) -> None:
        from wmrmoe_ray.core.experts import PlannerMemory

        self.agent = agent
        self.cfg = dataclasses.replace(agent.cfg.planner, plain_cem=True)
        pc = self.cfg
        self.memory = PlannerMemory.initial(1, pc.horizon, pc.action_dim, 1, pc.init_std, device=agent.device)
        self.gen = torch.Generator().manual_seed(seed)

    def step(self, inputs: dict[str, Any]) -> Any:
        from wmrmoe_ray.core.planner import plan

        parts, pc = self.agent.parts, self.cfg
        result = plan(
            parts.world_model,
            inputs["post"],
            inputs["obs"],
            pc,
            generator=self.gen,
            actor=parts.expert.actor if pc.use_rl_expert else None,
            rule=parts.rule if pc.use_rule_expert else None,
            router=None if pc.uniform_router else parts.router,
            memory=self.memory,
            lagrange_lambda=inputs["lagrange_lambda"],
            critic=parts.expert.values if pc.terminal_value else None,
            prev_action=inputs["prev_action"],
        )
        self.memory = result.memory
        return result


def _decision_row(trace: Any, cem: Any) -> dict[str, np.ndarray]:
    """Row 0 of one decision's trace and of its CEM shadow, as compact arrays."""
    tr = trace
    return {
        "router_weights": _np(tr.router_weights[0]),
        "budget": _np(tr.budget[0], np.int16),
        "uncertainty": _np(tr.uncertainty[0]),
        "uncertainty_per_dim": _np(tr.uncertainty_per_dim[0]),
        "elite_share": _np(tr.elite_share[0]),
        "elite_first_actions": _np(tr.elite_first_actions[0]),
        "elite_expert": _np(tr.elite_expert[0], np.int8),
        "feasible_count": _np(tr.feasible_count[0], np.int32),
        "fallback": _np(tr.fallback[0], np.bool_),
        "gmm_weights": _np(tr.gmm_weights[0]),
        "gmm_means": _np(tr.gmm_means[0]),
        "gmm_stds": _np(tr.gmm_stds[0]),
        "candidate_first_actions": _np(tr.candidate_first_actions[0], np.float16),
        "candidate_expert": _np(tr.candidate_expert[0], np.int8),
        "candidate_return": _np(tr.candidate_return[0], np.float16),
        "candidate_cost": _np(tr.candidate_cost[0], np.float16),
        "plan": _np(tr.plan[0]),
        "plan_cost": _np(tr.plan_cost[0]),
        "plan_return": _np(tr.plan_return[0]),
        "cem_action": _np(cem.action[0]),
        "cem_mean": _np(cem.trace.gmm_means[0, 0]),
        "cem_std": _np(cem.trace.gmm_stds[0, 0]),
        "cem_plan_cost": _np(cem.trace.plan_cost[0]),
    }


@torch.no_grad()
def open_loop(agent: Any, posts: Sequence[dict[str, torch.Tensor]], actions: np.ndarray, seed: int) -> tuple:
    """Decoded observations ``(T, H, D)`` and predicted costs ``(T, H)`` imagined from each step's
    posterior along the next ``H`` executed actions, NaN past the episode's end; and each
    posterior decoded ``(T, D)`` (the reconstruction of the observation it was inferred from)."""
    wm, pc = agent.parts.world_model, agent.cfg.planner
    T, H = len(posts), pc.horizon
    state = {k: torch.cat([p[k] for p in posts], 0) for k in ("deter", "stoch")}
    acts = torch.zeros(T, H, actions.shape[1])
    valid = np.zeros((T, H), dtype=bool)
    a = torch.as_tensor(actions, dtype=torch.float32)
    for k in range(H):
        n = T - k  # steps t with t + k < T
        acts[:n, k] = a[k:]
        valid[:n, k] = True
    gen = torch.Generator().manual_seed(seed)
    states = wm.rollout(state, acts, generator=gen, sample=pc.imagine_sample)
    feat = wm.features(states)
    decoded = wm.decode(feat).numpy().astype(np.float32)
    cost = wm.predict(feat).cost.numpy().astype(np.float32)
    decoded[~valid] = np.nan
    cost[~valid] = np.nan
    recon = wm.decode(wm.features(state)).numpy().astype(np.float32)
    return decoded, cost, recon


def record(
    policy_path: str, density: str, episodes: int, seed_bank: int, seed: int = 0, progress: bool = True
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """``(arrays, meta)``: every decision of ``episodes`` evaluation episodes (module docstring)."""
    from wmrmoe_ray.core.experts import EXPERT_NAMES
    from wmrmoe_ray.envs.config import CMDPConfig
    from wmrmoe_ray.envs.highway_cmdp import HighwayCMDPEnv
    from wmrmoe_ray.eval.checkpoint_policy import CheckpointPolicy
    from wmrmoe_ray.eval.episode import run_episode
    from wmrmoe_ray.eval.seeds import eval_seeds

    torch.set_num_threads(1)
    policy = CheckpointPolicy(policy_path, CMDPConfig(), {"seed": seed})
    agent = policy.agent
    agent.keep_plan = True
    env_cfg = CMDPConfig.from_dict({**policy.env_config, "density": density})
    env = HighwayCMDPEnv(env_cfg)
    rows: list[dict[str, np.ndarray]] = []
    outcomes = []
    t0 = time.perf_counter()
    seeds = eval_seeds(episodes, seed_bank)
    for e, ep_seed in enumerate(seeds):
        shadow = _CEMShadow(agent, 7_919 * (seed + 1) + int(ep_seed))
        posts: list[dict[str, torch.Tensor]] = []
        ep_rows: list[dict[str, np.ndarray]] = []

        def on_step(
            t: int,
            obs: Any,
            action: Any,
            nxt: Any,
            reward: float,
            info: dict[str, Any],
            ep_rows: list = ep_rows,
            posts: list = posts,
            shadow: _CEMShadow = shadow,
            e: int = e,
        ) -> None:
            inputs = agent.last_plan
            with torch.no_grad():
                cem = shadow.step(inputs)
            row = _decision_row(inputs["trace"], cem)
            row.update(
                episode=np.int32(e),
                t=np.int32(t),
                obs=np.asarray(obs, np.float32),
                next_obs=np.asarray(nxt, np.float32),
                action=np.asarray(action, np.float32),
                reward=np.float32(reward),
                cost=np.float32(info["cost"]),
                crashed=np.bool_(info["crashed"]),
            )
            posts.append({k: inputs["post"][k].detach().clone() for k in ("deter", "stoch")})
            ep_rows.append(row)

        rec = run_episode(env, policy, int(ep_seed), on_step=on_step)
        actions = np.stack([r["action"] for r in ep_rows])
        decoded, pred_cost, recon = open_loop(agent, posts, actions, 104_729 * (seed + 1) + int(ep_seed))
        for t, r in enumerate(ep_rows):
            r["pred_obs"] = decoded[t].astype(np.float16)
            r["pred_cost"] = pred_cost[t]
            r["recon_obs"] = recon[t].astype(np.float16)
        rows.extend(ep_rows)
        outcomes.append(
            {
                "episode": e,
                "seed": int(ep_seed),
                "steps": int(rec["steps"]),
                "success": bool(rec["success"]),
                "crashed": bool(rec["crashed"]),
                "return": float(rec["return"]),
                "cost": float(rec["cost"]),
            }
        )
        if progress:
            print(
                f"episode {e + 1}/{len(seeds)} (seed {ep_seed}): {rec['steps']} steps, "
                f"{'success' if rec['success'] else 'crash' if rec['crashed'] else 'off road'}, "
                f"return {rec['return']:.1f}, cost {rec['cost']:.2f} ({time.perf_counter() - t0:.0f} s)",
                file=sys.stderr,
                flush=True,
            )
    arrays = {k: np.stack([r[k] for r in rows]) for k in rows[0]}
    pc = agent.cfg.planner
    meta = {
        "policy": str(policy_path),
        "density": density,
        "seed_bank": seed_bank,
        "seed": seed,
        "episodes": outcomes,
        "decisions": len(rows),
        "planner": dataclasses.asdict(pc),
        "lagrange_lambda": float(policy.lagrange_lambda),
        "dt": 1.0 / env_cfg.policy_frequency,
        "layout": dataclasses.asdict(env.layout),
        "expert_names": list(EXPERT_NAMES),
        "wall_s": time.perf_counter() - t0,
    }
    return arrays, meta


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="wmrmoe record plans", description=__doc__.split("\n")[0])
    p.add_argument("--policy", required=True, help="a `wmrmoe train` run or checkpoint of the method")
    p.add_argument("--out", required=True, type=Path, help="directory for plans.npz and meta.json")
    p.add_argument("--density", default="medium", help="low, medium or high (default: %(default)s)")
    p.add_argument("--episodes", type=int, default=4, help="episodes to record (default: %(default)s)")
    p.add_argument("--seed-bank", type=int, default=1, help="evaluation seed bank (default: 1, validation)")
    p.add_argument("--seed", type=int, default=0, help="the planner's random seed (default: 0)")
    p.add_argument("--overwrite", action="store_true", help="replace a recording already in --out")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error(f"--episodes {args.episodes}: give at least 1")
    if args.density not in ("low", "medium", "high"):
        p.error(f"--density {args.density!r}: choose low, medium or high")
    if (args.out / PLANS_FILE).exists() and not args.overwrite:
        p.error(f"{args.out / PLANS_FILE} exists; pass --overwrite to replace it or choose another --out")
    from wmrmoe_ray.eval.checkpoint_policy import _is_checkpoint

    if not _is_checkpoint(args.policy):
        p.error(
            f"--policy {args.policy}: no planner checkpoint there (wmrmoe_policy.pt of the method or "
            "safedreamer, in the directory or its checkpoint/); give a `wmrmoe train --out` directory."
        )
    arrays, meta = record(args.policy, args.density, args.episodes, args.seed_bank, args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    tmp = args.out / (PLANS_FILE + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(args.out / PLANS_FILE)
    (args.out / META_FILE).write_text(json.dumps(meta, indent=2))
    n_eps = len(meta["episodes"])
    print(f"{meta['decisions']} decisions of {n_eps} episodes in {args.out}/ ({meta['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
