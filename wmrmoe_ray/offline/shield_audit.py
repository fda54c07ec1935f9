"""Where does a checkpoint's comfort cost come from, and what keeps its rule shield on?

``python -m wmrmoe_ray.offline.shield_audit --policy RUN_OR_CHECKPOINT [--density medium]
[--episodes 16] [--seed-bank 1] [--policy-option safety.layer=rule ...] [--json FILE]``

Runs the checkpoint's planner (the same :class:`~wmrmoe_ray.core.agent.Agent` step as
``wmrmoe eval``, one env, evaluation seeds of the given bank) and splits every step by what the
executed action was: a *switch on* (the shield takes over from the plan), a *switch off* (it hands
back), a *shield* step or a *plan* step. Per group and episode it gives the steps, the comfort
cost's acceleration and steering parts (the env's ``w_a |da|`` and ``w_s |ddelta|``) and the
efficiency reward. For the rule safety layer's shield (``safety.layer = "rule"``) it gives the share of
steps on which each trigger holds (the plan's cost above its budget, the rule expert braking below
``-safety.brake`` on the real observation) and on which only the dwell and its releases keep it on,
and, at the switches on, the share the brake trigger caused, the rule expert's acceleration and the
executed acceleration of the step before. No Ray; one process.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

GROUPS = ("switch on", "switch off", "shield", "plan")


def audit(
    policy_path: str,
    density: str,
    episodes: int,
    seed_bank: int,
    options: dict[str, Any] | None = None,
) -> dict[str, Any]:
    from wmrmoe_ray.envs.config import CMDPConfig
    from wmrmoe_ray.envs.highway_cmdp import HighwayCMDPEnv
    from wmrmoe_ray.eval.checkpoint_policy import CheckpointPolicy
    from wmrmoe_ray.eval.episode import run_episode
    from wmrmoe_ray.eval.seeds import eval_seeds

    policy = CheckpointPolicy(policy_path, CMDPConfig(), options or {})
    env_cfg = CMDPConfig.from_dict({**policy.env_config, "density": density})
    env = HighwayCMDPEnv(env_cfg)
    sc, layer = policy.cfg.safety, policy.agent.safety
    rule = layer.rule if layer is not None else policy.agent.parts.rule
    budget = layer.budget if layer is not None else float("inf")
    w_a, w_s = env_cfg.reward.w_a, env_cfg.reward.w_s
    rows: list[dict[str, Any]] = []
    crashes = 0
    for seed in eval_seeds(episodes, seed_bank):
        last = {"prev": np.zeros(2), "shielded": False}

        def on_step(
            t: int, obs: Any, action: Any, nxt: Any, reward: float, info: dict[str, Any], last: dict = last
        ) -> None:
            nonlocal crashes
            with torch.no_grad():
                safe = rule(torch.as_tensor(obs, dtype=torch.float32)[None]).clamp(-1.0, 1.0)[0]
            action = np.asarray(action, dtype=np.float64).reshape(-1)
            trace = policy.last_trace
            shielded = float(trace["shielded"][0]) > 0.5
            prev, prev_shielded = last["prev"], last["shielded"]
            da, ds = np.abs(np.clip(action, -1.0, 1.0) - prev)
            group = "shield" if shielded else "plan"
            if shielded != prev_shielded:
                group = "switch on" if shielded else "switch off"
            rows.append(
                {
                    "group": group,
                    "shielded": shielded,
                    "cost_trigger": float(trace["plan_cost"][0]) > budget,
                    "brake_trigger": layer is not None and sc.brake > 0.0 and float(safe[0]) < -sc.brake,
                    "rule_accel": float(safe[0]),
                    "prev_accel": float(prev[0]),
                    "comfort_accel": -w_a * float(da),
                    "comfort_steer": -w_s * float(ds),
                    "efficiency": float(info["reward_effi"]),
                    "env_comfort": float(info["reward_comf"]),
                }
            )
            last["prev"], last["shielded"] = np.clip(action, -1.0, 1.0), shielded
            crashes += bool(info["crashed"])

        run_episode(env, policy, seed, on_step)
    return _summarise(rows, episodes, crashes, policy_path, density, seed_bank, options or {})


def _summarise(
    rows: list[dict[str, Any]],
    episodes: int,
    crashes: int,
    policy_path: str,
    density: str,
    seed_bank: int,
    options: dict[str, Any],
) -> dict[str, Any]:
    def col(name: str, sel: list[dict[str, Any]]) -> np.ndarray:
        return np.array([r[name] for r in sel], dtype=np.float64)

    groups = {}
    for g in GROUPS:
        sel = [r for r in rows if r["group"] == g]
        groups[g] = {
            "steps": len(sel) / episodes,
            "comfort_accel": float(col("comfort_accel", sel).sum()) / episodes,
            "comfort_steer": float(col("comfort_steer", sel).sum()) / episodes,
            "efficiency": float(col("efficiency", sel).sum()) / episodes,
        }
    n = max(len(rows), 1)
    cost, brake, on = col("cost_trigger", rows), col("brake_trigger", rows), col("shielded", rows)
    onsets = [r for r in rows if r["group"] == "switch on"]
    mean = lambda a: float(a.mean()) if a.size else float("nan")  # noqa: E731
    return {
        "policy": policy_path,
        "density": density,
        "seed_bank": seed_bank,
        "options": options,
        "episodes": episodes,
        "steps": len(rows),
        "crashes": crashes,
        "groups": groups,
        "comfort": sum(g["comfort_accel"] + g["comfort_steer"] for g in groups.values()),
        "env_comfort": float(col("env_comfort", rows).sum()) / episodes,  # the env's own sum
        "efficiency": sum(g["efficiency"] for g in groups.values()),
        "shielded": float(on.sum()) / n,
        "cost_trigger": float(cost.sum()) / n,
        "brake_trigger": float(brake.sum()) / n,
        "dwell_only": float((on * (1 - np.maximum(cost, brake))).sum()) / n,
        "onsets_by_brake": mean(col("brake_trigger", onsets)),
        "onset_rule_accel": mean(col("rule_accel", onsets)),
        "onset_prev_accel": mean(col("prev_accel", onsets)),
    }


def render(r: dict[str, Any]) -> str:
    lines = [
        f"{r['policy']} at {r['density']} density, seed bank {r['seed_bank']}: {r['episodes']} "
        f"episodes, {r['crashes']} collisions; per episode efficiency {r['efficiency']:.1f}, "
        f"comfort {r['comfort']:.1f}",
        f"shield on {100 * r['shielded']:.0f} % of steps: plan cost above its budget "
        f"{100 * r['cost_trigger']:.0f} %, rule brake trigger {100 * r['brake_trigger']:.0f} %, "
        f"dwell and releases alone {100 * r['dwell_only']:.0f} %",
        f"switches on: {100 * r['onsets_by_brake']:.0f} % by the brake trigger; rule acceleration "
        f"{r['onset_rule_accel']:+.2f}, executed acceleration the step before {r['onset_prev_accel']:+.2f}",
        "| steps | per episode | comfort: acceleration | comfort: steering | efficiency |",
        "|---|---|---|---|---|",
    ]
    for g, s in r["groups"].items():
        lines.append(
            f"| {g} | {s['steps']:.1f} | {s['comfort_accel']:.2f} | {s['comfort_steer']:.2f} | "
            f"{s['efficiency']:.1f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    from wmrmoe_ray.offline._audit_cli import (
        add_policy_option,
        audit_parser,
        check_audit_args,
        policy_options,
    )

    p = audit_parser("python -m wmrmoe_ray.offline.shield_audit", __doc__ or "", 16, 1)
    add_policy_option(p, "safety.layer=rule")
    a = p.parse_args(argv)
    check_audit_args(p, a)
    options = policy_options(p, a, "safety.layer=rule")
    torch.set_num_threads(1)
    from wmrmoe_ray.core.strict_config import ConfigError

    try:
        r = audit(a.policy, a.density, a.episodes, a.seed_bank, options)
    except ConfigError as exc:  # a bad --density
        p.error(str(exc))
    if a.json:
        Path(a.json).write_text(json.dumps(r, indent=1))
    print(render(r), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
