"""Why a planner leaves the road: at every step of one group of 8 episodes (validation bank 1, from
index LO, in lockstep as `wmrmoe eval` runs them), the executed plan's predicted H-step cost beside
the world model's prediction for a *hold* plan (zero acceleration and steering for H steps, rolled
out from the same posterior with the most likely latent classes) and that hold plan's realised cost
(the same H steps on a copy of the env).

python docs/records/2026-12-24/baselines/escape.py CHECKPOINT DENSITY [LO] [STEPS] [KEY=VALUE ...]

(KEY=VALUE: `wmrmoe eval --policy-option`s, e.g. `planner.use_memory_expert=true`.)

Per step: `pc` the executed plan's predicted cost, `feas` the share of candidates within d_H,
`hold` the hold plan's predicted sum of alive-weighted costs (the planner's C), `hold_c1` its
predicted cost of the first step, `hold_end` its predicted probability of ending within H,
`hold_real` / `hold_real_end` the hold plan's realised cost and whether it ended the episode.
The last lines give the means over every printed step.
"""

import copy
import sys

import numpy as np
import torch

from wmrmoe_ray.cli.common import parse_assignments
from wmrmoe_ray.envs.config import CMDPConfig
from wmrmoe_ray.envs.highway_cmdp import HighwayCMDPEnv
from wmrmoe_ray.eval.checkpoint_policy import CheckpointBatchPolicy
from wmrmoe_ray.eval.seeds import eval_seeds


def hold_prediction(policy: CheckpointBatchPolicy, i: int, horizon: int) -> tuple[float, float, float]:
    """The world model's (alive-weighted H-step cost, first-step cost, P(end within H)) of the
    hold plan from episode ``i``'s current posterior."""
    wm = policy.agent.parts.world_model
    state = {k: policy._state[k][i : i + 1] for k in ("deter", "stoch")}
    with torch.no_grad():
        states = wm.rollout(state, torch.zeros(1, horizon, 2), sample=False)
        pred = wm.predict(wm.features(states))
    cost, cont = pred.cost[0], pred.cont[0]
    alive = torch.cumprod(torch.cat([torch.ones(1), cont[:-1]]), 0)
    return float((alive * cost).sum()), float(cost[0]), float(1.0 - alive[-1] * cont[-1])


def hold_realised(env: HighwayCMDPEnv, horizon: int) -> tuple[float, bool]:
    """The hold plan's realised cost over ``horizon`` steps on a copy of ``env``, and whether it ended."""
    twin = copy.deepcopy(env)
    total = 0.0
    for _ in range(horizon):
        _, _, terminated, truncated, info = twin.step(np.zeros(2))
        total += float(info.get("cost", 0.0))
        if terminated or truncated:
            return total, bool(terminated)
    return total, False


def main() -> None:
    torch.set_num_threads(1)
    ck, density = sys.argv[1], sys.argv[2]
    lo = int(sys.argv[3]) if len(sys.argv) > 3 else 0
    max_steps = int(sys.argv[4]) if len(sys.argv) > 4 else 40
    cfg = CMDPConfig.from_dict({"density": density})
    seeds = eval_seeds(lo + 8, 1)[lo : lo + 8]
    policy = CheckpointBatchPolicy(ck, cfg, parse_assignments(sys.argv[5:], "options"))
    horizon = policy.agent.cfg.planner.horizon
    envs = [HighwayCMDPEnv(cfg) for _ in seeds]
    first = [e.reset(seed=s) for e, s in zip(envs, seeds, strict=True)]
    obs = np.stack([o for o, _ in first])
    policy.reset(seeds=list(seeds), infos=[i for _, i in first])
    live = np.ones(len(seeds), dtype=bool)
    rows = []
    t = 0
    while live.any() and t < max_steps:
        actions = policy.act(obs, live)
        trace = policy.last_trace
        for row, i in enumerate(np.flatnonzero(live)):
            pred, c1, end = hold_prediction(policy, int(i), horizon)
            real, real_end = hold_realised(envs[i], horizon)
            v = envs[i].unwrapped.vehicle
            o, _, terminated, truncated, info = envs[i].step(actions[i])
            pc, feas = float(trace["plan_cost"][row]), float(trace["feasible_frac"][row])
            rows.append((pc, feas, pred, c1, end, real, float(real_end)))
            print(
                f"seed {seeds[i]} t {t:3d} y {v.position[1]:6.2f} h {v.heading:+.3f} v {v.speed:5.1f} "
                f"a [{actions[i][0]:+.2f} {actions[i][1]:+.2f}] pc {pc:5.2f} feas {feas:.3f} "
                f"hold {pred:5.2f} hold_c1 {c1:.3f} hold_end {end:.2f} hold_real {real:5.2f} "
                f"hold_real_end {int(real_end)} cost {info.get('cost', 0.0):.2f} ended {int(terminated)}"
            )
            obs[i] = o
            live[i] = not (terminated or truncated)
        t += 1
    m = np.asarray(rows).mean(0)
    names = ("pc", "feas", "hold", "hold_c1", "hold_end", "hold_real", "hold_real_end")
    print("means over", len(rows), "steps:", " ".join(f"{n} {x:.3f}" for n, x in zip(names, m, strict=True)))


if __name__ == "__main__":
    main()
