"""Why does a trained checkpoint crash? Its planner's predicted cost against what followed.

``python -m wmrmoe_ray.offline.crash_audit --policy RUN_OR_CHECKPOINT [--density medium]
[--episodes 20] [--seed-bank 0] [--json FILE]``

Runs the checkpoint's planner (the same :class:`~wmrmoe_ray.core.agent.Agent` step as
``wmrmoe eval``, evaluation seeds of the given bank) and records, at every step, the predicted
H-step cost of the executed plan (``plan_cost``, what the constraint ``C <= d_H`` judges), whether
the plan was feasible, the router weights, and the realised cost of the next H steps
(``gamma_c``-discounted, up to the episode's end). Steps are grouped into *pre-crash* (within H
steps before a collision) and *other*; the report gives, per group, the mean predicted and
realised H-step cost, the share of steps whose plan was judged feasible, the mean router
weights and the share of steps where the rule safety layer's shield acted (``safety.layer =
"rule"``; 0 without the layer). A world model that sees collisions coming predicts a high cost on
pre-crash steps; a planner that crashes on plans it judged feasible is misled by the model, not by
the constraint. No Ray; one process.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch


def audit(policy_path: str, density: str, episodes: int, seed_bank: int) -> dict[str, Any]:
    from wmrmoe_ray.envs.config import CMDPConfig
    from wmrmoe_ray.envs.highway_cmdp import HighwayCMDPEnv
    from wmrmoe_ray.eval.checkpoint_policy import CheckpointPolicy
    from wmrmoe_ray.eval.episode import run_episode
    from wmrmoe_ray.eval.seeds import eval_seeds

    policy = CheckpointPolicy(policy_path, CMDPConfig(), {})  # the policy does not read env_cfg
    env_cfg = CMDPConfig.from_dict({**policy.env_config, "density": density})
    cfg, lam = policy.cfg, policy.lagrange_lambda
    env = HighwayCMDPEnv(env_cfg)
    H, gamma_c, d_h = cfg.planner.horizon, cfg.planner.gamma_c, cfg.planner.cost_budget
    steps: list[dict[str, Any]] = []
    episodes_out = []
    for seed in eval_seeds(episodes, seed_bank):
        ep: list[dict[str, Any]] = []

        def on_step(
            t: int, obs: Any, action: Any, nxt: Any, reward: float, info: dict[str, Any], ep: list = ep
        ) -> None:
            trace = policy.last_trace
            ep.append(
                {
                    "plan_cost": float(trace["plan_cost"][0]),
                    "feasible": float(trace["plan_cost"][0]) <= d_h,
                    "feasible_frac": float(trace["feasible_frac"][0]),
                    "shielded": float(trace["shielded"][0]) > 0.5,
                    "w": [float(x) for x in trace["router_weights"][0]],
                    "cost": float(info["cost"]),
                    "crashed": bool(info["crashed"]),
                }
            )

        crashed = bool(run_episode(env, policy, seed, on_step)["crashed"])
        costs = np.array([s["cost"] for s in ep])
        T = len(ep)
        crash_t = next((t for t, s in enumerate(ep) if s["crashed"]), None)
        for t, s in enumerate(ep):
            window = costs[t : t + H]  # the step's own cost comes after its action
            s["realised"] = float(np.sum(window * gamma_c ** np.arange(len(window))))
            s["group"] = "pre-crash" if crash_t is not None and crash_t - H < t <= crash_t else "other"
        steps += ep
        episodes_out.append({"seed": seed, "steps": T, "crashed": crashed, "crash_step": crash_t})
    groups: dict[str, Any] = {}
    for g in ("pre-crash", "other"):
        sel = [s for s in steps if s["group"] == g]
        if not sel:
            continue
        groups[g] = {
            "steps": len(sel),
            "predicted_cost": float(np.mean([s["plan_cost"] for s in sel])),
            "realised_cost": float(np.mean([s["realised"] for s in sel])),
            "plan_judged_feasible": float(np.mean([s["feasible"] for s in sel])),
            "candidates_feasible": float(np.mean([s["feasible_frac"] for s in sel])),
            "shielded": float(np.mean([s["shielded"] for s in sel])),
            "w_rl_memory_rule": [float(x) for x in np.mean([s["w"] for s in sel], axis=0)],
        }
    return {
        "policy": policy_path,
        "density": density,
        "episodes": len(episodes_out),
        "crashes": sum(e["crashed"] for e in episodes_out),
        "horizon": H,
        "gamma_c": gamma_c,
        "cost_budget": d_h,
        "lagrange_lambda": lam,
        "groups": groups,
        "per_episode": episodes_out,
    }


def render(r: dict[str, Any]) -> str:
    lines = [
        f"{r['policy']} at {r['density']} density: {r['crashes']} collisions in {r['episodes']} episodes; "
        f"H = {r['horizon']}, d_H = {r['cost_budget']}, lambda = {r['lagrange_lambda']:.2f}",
        "| steps | n | predicted H-step cost | realised H-step cost | plan judged feasible | "
        "candidates feasible | rule shield acted | w rl / memory / rule |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for g, s in r["groups"].items():
        w = " / ".join(f"{x:.2f}" for x in s["w_rl_memory_rule"])
        lines.append(
            f"| {g} | {s['steps']} | {s['predicted_cost']:.2f} | {s['realised_cost']:.2f} | "
            f"{100 * s['plan_judged_feasible']:.0f} % | {100 * s['candidates_feasible']:.0f} % | "
            f"{100 * s['shielded']:.0f} % | {w} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    from wmrmoe_ray.offline._audit_cli import audit_parser, check_audit_args

    p = audit_parser("python -m wmrmoe_ray.offline.crash_audit", __doc__ or "", 20, 0)
    a = p.parse_args(argv)
    check_audit_args(p, a)
    torch.set_num_threads(1)
    r = audit(a.policy, a.density, a.episodes, a.seed_bank)
    if a.json:
        Path(a.json).write_text(json.dumps(r, indent=1))
    print(render(r), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
