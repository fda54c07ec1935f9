"""How well a checkpoint's latent holds the scene: on one evaluation group of 8 episodes (as
`replay.py` replays it), the world model's decoded posterior of every observation against the
observation itself, in metres and m/s. Mean absolute error of the ego's lateral position and speed
and of the nearest neighbours' (slots 0-2, where present) dx, dy and dvx.

python docs/records/2026-12-24/traces/decode_error.py CHECKPOINT DENSITY LO
"""

import sys

import numpy as np
from replay import decoded, replay

from wmrmoe_ray.core.layout import DEFAULT_LAYOUT

FEATURES = {"ego y": 1, "ego vx": 2}
FEATURES |= {f"nb{k} {n}": 6 + 6 * k + j for k in range(3) for j, n in enumerate(("dx", "dy", "dvx"))}


def main() -> None:
    ck, density, lo = sys.argv[1], sys.argv[2], int(sys.argv[3])
    errors: dict[str, list[float]] = {name: [] for name in FEATURES}
    for s in replay(ck, density, lo):
        true = DEFAULT_LAYOUT.to_physical(s.seen)
        rec = DEFAULT_LAYOUT.to_physical(decoded(s.policy, s.index))
        for name, j in FEATURES.items():
            slot = (j - 6) // 6 if j >= 6 else None
            if slot is None or abs(s.seen[6 + 6 * slot + 4]) + abs(s.seen[6 + 6 * slot + 5]) > 0:
                errors[name].append(abs(float(rec[j] - true[j])))
    print(f"{ck} {density} group {lo}: {len(errors['ego y'])} steps")
    print(" | ".join(f"{name} {np.mean(v):.2f}" for name, v in errors.items()))


if __name__ == "__main__":
    main()
