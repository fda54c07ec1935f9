"""Step-by-step trace of one evaluation group of a checkpoint: the same 8 episodes in lockstep as
`wmrmoe eval` runs them (group = 8 consecutive seeds of test bank 0 from index LO), printing for
the watched episodes every step's gap to the vehicle ahead in the ego's lane and its speed, the
ego's lateral position, heading and speed, the executed action, the plan's predicted cost, the
share of candidates judged feasible, the router's weights (RL, memory, rule) and the env's cost.

python docs/records/2026-12-24/traces/replay.py CHECKPOINT DENSITY LO WATCHED[,WATCHED...] [DECODE_FROM]

e.g. `... docs/records/2026-12-24/checkpoints/s0-110k low 24 5` (the outputs beside this file).
With DECODE_FROM, from that step on each watched line is followed by the three nearest
neighbours' `(dx, dy, dvx)` (m, m/s) of the observation and of the world model's decoded
posterior for it (`true` and `dec`).
The group's generator is seeded as `wmrmoe eval` seeds it, so the episodes are those of the
evaluation's records (the main command's `eval/episodes.parquet`). `decode_error.py` replays a
group with :func:`replay` too.
"""

import sys
from collections.abc import Iterator
from typing import Any, NamedTuple

import numpy as np
import torch

from wmrmoe_ray.core.layout import DEFAULT_LAYOUT
from wmrmoe_ray.core.networks import symexp
from wmrmoe_ray.envs.config import CMDPConfig
from wmrmoe_ray.envs.highway_cmdp import HighwayCMDPEnv
from wmrmoe_ray.eval.checkpoint_policy import CheckpointBatchPolicy
from wmrmoe_ray.eval.seeds import eval_seeds


class Step(NamedTuple):
    """One episode's step of a replayed group, after the env has stepped."""

    policy: CheckpointBatchPolicy
    env: Any
    index: int  # the episode's place in the group
    seed: int
    t: int
    seen: np.ndarray  # the observation the policy acted on
    action: np.ndarray
    row: int  # the episode's row in the planner's trace (the live episodes)
    info: dict[str, Any]


def replay(ck: str, density: str, lo: int) -> Iterator[Step]:
    """The group of 8 test-bank-0 episodes from index ``lo`` in lockstep, as `wmrmoe eval` runs it."""
    torch.set_num_threads(1)
    cfg = CMDPConfig.from_dict({"density": density})
    seeds = eval_seeds(lo + 8, 0)[lo : lo + 8]
    policy = CheckpointBatchPolicy(ck, cfg, {})
    envs = [HighwayCMDPEnv(cfg) for _ in seeds]
    first = [e.reset(seed=s) for e, s in zip(envs, seeds, strict=True)]
    obs = np.stack([o for o, _ in first])
    policy.reset(seeds=list(seeds), infos=[i for _, i in first])
    live = np.ones(len(seeds), dtype=bool)
    t = 0
    while live.any():
        seen = obs.copy()
        actions = policy.act(obs, live)
        for row, i in enumerate(np.flatnonzero(live)):
            o, _, terminated, truncated, info = envs[i].step(actions[i])
            yield Step(policy, envs[i], int(i), seeds[i], t, seen[i], actions[i], row, info)
            obs[i] = o
            live[i] = not (terminated or truncated)
        t += 1


def line(s: Step) -> str:
    v = s.env.unwrapped.vehicle
    front, _ = s.env.unwrapped.road.neighbour_vehicles(v, v.lane_index)
    gap = front.position[0] - v.position[0] if front is not None else float("nan")
    vf = front.speed if front is not None else float("nan")
    trace = s.policy.last_trace
    w = np.round(trace["router_weights"][s.row].numpy(), 2)
    cost = float(trace["plan_cost"][s.row])
    return (
        f"seed {s.seed} t {s.t:3d} gap {gap:5.1f} vf {vf:4.1f} y {v.position[1]:6.2f} h {v.heading:+.3f} "
        f"v {v.speed:5.1f} a [{s.action[0]:+.2f} {s.action[1]:+.2f}] pc {cost:.2f} "
        f"feas {float(trace['feasible_frac'][s.row]):.2f} w {w} cost {s.info.get('cost', 0.0):.2f} "
        f"off {s.info.get('offroad')}"
    )


def neighbours(obs: np.ndarray) -> str:
    x = DEFAULT_LAYOUT.to_physical(obs)
    return " ".join(f"({x[6 + 6 * k]:6.1f},{x[7 + 6 * k]:5.1f},{x[8 + 6 * k]:5.1f})" for k in range(3))


def decoded(policy: CheckpointBatchPolicy, i: int) -> np.ndarray:
    """The world model's decoded posterior of episode ``i``'s last observation (normalised features)."""
    wm = policy.agent.parts.world_model
    state = {k: policy._state[k][i : i + 1] for k in ("deter", "stoch")}
    with torch.no_grad():
        return symexp(wm.decode(wm.features(state)))[0].numpy()


def main() -> None:
    ck, density, lo = sys.argv[1], sys.argv[2], int(sys.argv[3])
    watch = {int(x) for x in sys.argv[4].split(",")}
    decode_from = int(sys.argv[5]) if len(sys.argv) > 5 else None
    for s in replay(ck, density, lo):
        if s.index in watch:
            print(line(s))
            if decode_from is not None and s.t >= decode_from:
                print(f"    true {neighbours(s.seen)}\n    dec  {neighbours(decoded(s.policy, s.index))}")


if __name__ == "__main__":
    main()
