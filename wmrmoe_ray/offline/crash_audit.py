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
the constraint.

``--plan-truth`` adds what the executed plan would truly cost: at every decision the env is copied
(:func:`~wmrmoe_ray.eval.oracle.copy_sim_state`) and the whole H-step plan is played open loop on
the copy, its ``gamma_c``-discounted cost summed (``plan_true_cost``). Against ``plan_cost`` that
separates the model's bias on the chosen plan (the optimizer's curse included: the plan was picked
*because* its imagined cost was low) from what the later re-planning changes, and gives the share of
plans judged feasible that truly exceed ``d_H``. ``--policy-option planner.<key>=VALUE`` audits the
checkpoint with other planner settings (e.g. ``planner.rescore_samples=16``). No Ray; one process.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch


class _PlanTruth:
    """Wraps a checkpoint policy: after each ``act`` the executed plan's true H-step cost.

    The env is at the decision's state while the policy acts (the harness steps it after), so the
    plan is played on a copy of it taken there; the copy keeps its own generator. Beside the plan,
    the same for the final GMM's M means (the planner's own alternatives): their true cost, and
    the model's one-sample predicted cost of the plan and of each mean, rolled out afresh from the
    decision's posterior (a generator of the audit's, so the policy's draws are unchanged)."""

    def __init__(self, policy: Any, env: Any, gamma_c: float) -> None:
        self.policy, self.env, self.gamma_c = policy, env, gamma_c
        self.scratch: Any = None
        self.alt_true = np.full(1, np.nan)  # (1 + M,): the plan, then the GMM means
        self.alt_pred = np.zeros(0)
        self.gen = torch.Generator()
        policy.agent.keep_plan = True

    @property
    def last_trace(self) -> dict[str, torch.Tensor]:
        return self.policy.last_trace

    @property
    def true_cost(self) -> float:
        """The executed plan's true H-step cost at the last decision."""
        return float(self.alt_true[0])

    def episode_stats(self) -> dict[str, float]:
        return self.policy.episode_stats()

    def reset(self, *, seed: int, info: dict[str, Any]) -> None:
        from wmrmoe_ray.eval.oracle import new_copy

        self.policy.reset(seed=seed, info=info)
        self.scratch = new_copy(self.env, np.random.default_rng(seed))
        self.gen.manual_seed(7_919 + int(seed))

    def _play(self, seq: np.ndarray) -> float:
        from wmrmoe_ray.eval.oracle import copy_sim_state

        copy_sim_state(self.env, self.scratch)
        total = 0.0
        for h, a in enumerate(seq):
            _, _, terminated, truncated, info = self.scratch.step(a)
            total += self.gamma_c**h * float(info["cost"])
            if terminated or truncated:
                break
        return total

    def _predict(self, seqs: torch.Tensor) -> np.ndarray:
        """The model's one-sample H-step cost of open-loop sequences (K, H, A) from the decision."""
        from wmrmoe_ray.core.planner import _rollout

        kept = self.policy.agent.last_plan
        _, _, cost = _rollout(
            self.policy.agent.parts.world_model,
            kept["post"],
            seqs[None],
            None,
            cfg=self.policy.cfg.planner,
            generator=self.gen,
            obs=kept["obs"],
            actor=None,
            rule=None,
            rule_noise=None,
            critic=None,
            lagrange_lambda=kept["lagrange_lambda"],
            prev_action=kept["prev_action"],
        )
        return cost[0].double().numpy()

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        action = self.policy.act(obs)
        trace = self.policy.agent.last_plan["trace"]
        seqs = torch.cat([trace.plan[:1], trace.gmm_means[0]], 0).float()  # (1 + M, H, A)
        self.alt_true = np.array([self._play(x) for x in seqs.double().numpy()])
        self.alt_pred = self._predict(seqs)
        return action


def audit(
    policy_path: str,
    density: str,
    episodes: int,
    seed_bank: int,
    options: dict[str, Any] | None = None,
    plan_truth: bool = False,
) -> dict[str, Any]:
    from wmrmoe_ray.envs.config import CMDPConfig
    from wmrmoe_ray.envs.highway_cmdp import HighwayCMDPEnv
    from wmrmoe_ray.eval.checkpoint_policy import CheckpointPolicy
    from wmrmoe_ray.eval.episode import run_episode
    from wmrmoe_ray.eval.seeds import eval_seeds

    policy = CheckpointPolicy(policy_path, CMDPConfig(), dict(options or {}))  # env_cfg is not read
    env_cfg = CMDPConfig.from_dict({**policy.env_config, "density": density})
    cfg, lam = policy.cfg, policy.lagrange_lambda
    env = HighwayCMDPEnv(env_cfg)
    H, gamma_c, d_h = cfg.planner.horizon, cfg.planner.gamma_c, cfg.planner.cost_budget
    truth = _PlanTruth(policy, env, gamma_c) if plan_truth else None
    actor = truth if truth is not None else policy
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
                    "alt_true": truth.alt_true if truth is not None else None,
                    "alt_pred": truth.alt_pred if truth is not None else None,
                }
            )

        crashed = bool(run_episode(env, actor, seed, on_step)["crashed"])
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
        if truth is not None:
            groups[g].update(_truth_stats(sel, d_h))
    return {
        "policy": policy_path,
        "density": density,
        "episodes": len(episodes_out),
        "crashes": sum(e["crashed"] for e in episodes_out),
        "horizon": H,
        "gamma_c": gamma_c,
        "cost_budget": d_h,
        "lagrange_lambda": lam,
        "options": dict(options or {}),
        "plan_truth": plan_truth,
        "all": _truth_stats(steps, d_h) if truth is not None else {},
        "groups": groups,
        "per_episode": episodes_out,
    }


def _truth_stats(sel: list[dict[str, Any]], d_h: float) -> dict[str, float]:
    """The executed plans' predicted against true H-step cost over the steps ``sel``."""
    pred = np.array([s["plan_cost"] for s in sel])
    true = np.array([s["alt_true"][0] for s in sel])
    judged = pred <= d_h
    return {
        "predicted_cost": float(pred.mean()),
        "plan_true_cost": float(true.mean()),
        "plan_cost_bias": float((pred - true).mean()),  # < 0: the model is optimistic on its choice
        "truly_feasible": float((true <= d_h).mean()),
        # of the plans the constraint judged feasible, the share that truly exceed d_H
        "judged_feasible_truly_not": float((true[judged] > d_h).mean()) if judged.any() else float("nan"),
        "pred_true_corr": float(np.corrcoef(pred, true)[0, 1]) if min(true.std(), pred.std()) > 0 else np.nan,
        **_alternative_stats(sel, d_h),
    }


def _alternative_stats(sel: list[dict[str, Any]], d_h: float) -> dict[str, float]:
    """Exploitation or a blind model? The plan's bias re-predicted afresh, against the bias on the
    GMM's means (the planner's own alternatives, not chosen for a low imagined cost), and how often
    one of those means was truly feasible."""
    true = np.stack([s["alt_true"] for s in sel])  # (T, 1 + M)
    pred = np.stack([s["alt_pred"] for s in sel])
    return {
        "plan_fresh_bias": float((pred[:, 0] - true[:, 0]).mean()),
        "means_true_cost": float(true[:, 1:].mean()),
        "means_bias": float((pred[:, 1:] - true[:, 1:]).mean()),
        "some_mean_truly_feasible": float((true[:, 1:].min(1) <= d_h).mean()),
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
    if r.get("plan_truth"):
        lines += [
            "",
            "The executed plan played open loop on a copy of the env (its true H-step cost):",
            "| steps | predicted | true | predicted - true | truly feasible | judged feasible, truly not | "
            "corr(predicted, true) |",
            "|---|---|---|---|---|---|---|",
        ]
        for g, s in [*r["groups"].items(), ("all", r["all"])]:
            lines.append(
                f"| {g} | {s['predicted_cost']:.2f} | {s['plan_true_cost']:.2f} | "
                f"{s['plan_cost_bias']:+.2f} | {100 * s['truly_feasible']:.0f} % | "
                f"{100 * s['judged_feasible_truly_not']:.0f} % | {s['pred_true_corr']:.2f} |"
            )
        lines += [
            "",
            "Exploitation or a blind model? One fresh model sample of the plan and of the final GMM's means, "
            "against their true cost:",
            "| steps | plan: predicted - true (fresh) | means: true cost | means: predicted - true | "
            "some mean truly feasible |",
            "|---|---|---|---|---|",
        ]
        for g, s in [*r["groups"].items(), ("all", r["all"])]:
            lines.append(
                f"| {g} | {s['plan_fresh_bias']:+.2f} | {s['means_true_cost']:.2f} | "
                f"{s['means_bias']:+.2f} | {100 * s['some_mean_truly_feasible']:.0f} % |"
            )
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    from wmrmoe_ray.offline._audit_cli import (
        add_policy_option,
        audit_parser,
        check_audit_args,
        policy_options,
    )

    p = audit_parser("python -m wmrmoe_ray.offline.crash_audit", __doc__ or "", 20, 0)
    p.add_argument(
        "--plan-truth", action="store_true", help="also play each executed plan open loop on an env copy"
    )
    add_policy_option(p, "planner.rescore_samples=16")
    a = p.parse_args(argv)
    check_audit_args(p, a)
    a.options = policy_options(p, a, "planner.rescore_samples=16")
    torch.set_num_threads(1)
    r = audit(a.policy, a.density, a.episodes, a.seed_bank, a.options, a.plan_truth)
    if a.json:
        Path(a.json).write_text(json.dumps(r, indent=1))
    print(render(r), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
