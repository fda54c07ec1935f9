"""``scene_from_road`` built with one array constructor per field instead of a per-vehicle loop.

Same values as :func:`wmrmoe_ray.envs.scene.scene_from_road` (it copies float64 values; no
arithmetic happens), read from the vehicle objects at call time.
"""

from __future__ import annotations

import numpy as np

from wmrmoe_ray.envs.scene import Scene


def scene_from_road(road, ego) -> Scene:
    others = [v for v in road.vehicles if v is not ego]
    if others:
        position = np.array([v.position for v in others], dtype=np.float64).reshape(len(others), 2)
    else:
        position = np.empty((0, 2))
    return Scene(
        ego_position=np.array(ego.position, dtype=np.float64),
        ego_heading=float(ego.heading),
        ego_speed=float(ego.speed),
        position=position,
        heading=np.array([v.heading for v in others], dtype=np.float64),
        speed=np.array([v.speed for v in others], dtype=np.float64),
    )
