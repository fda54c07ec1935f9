"""The RL expert alone and the weave check for each checkpoint given (docs/records/2026-12-21/README.md)."""

import sys

from wmrmoe_ray.offline.proposal_check import actor_alone, weave_check

for p in sys.argv[1:]:
    r = actor_alone(p, "medium", 8, 1)
    print(
        p,
        "alone:",
        {
            k: r[k]
            for k in ("crashes", "departures", "mean_steps", "mean_speed", "mean_action", "mean_abs_action")
        },
    )
    for w in weave_check(p, "medium", 8, 1):
        print(p, "weave:", {k: (round(v, 2) if isinstance(v, float) else v) for k, v in w.items()})
