"""``Vehicle.create_random`` without the per-vehicle lane projection of every earlier vehicle.

Stock places a new vehicle ``offset * U[0.9, 1.1]`` ahead of
``np.max([lane.local_coordinates(v.position)[0] for v in road.vehicles])``, projecting each of the N
earlier vehicles (two ``np.dot`` calls each) on every spawn. On a
:class:`~wmrmoe_ray.envs.fast.geometry.StraightRoad` lane the projection is the exact
``(x - start_x) + 0.0``, which is monotone in ``x``, so the maximum is ``(max x - start_x) + 0.0``:
one plain-Python ``max`` over the x coordinates. Every random draw is the same call, with the same
arguments, in the same order as stock's, so the generator's stream is consumed identically.
"""

from __future__ import annotations

import numpy as np
from highway_env.road.road import Road
from highway_env.vehicle.kinematics import Vehicle

from wmrmoe_ray.envs.fast.geometry import StraightRoad


def create_random(
    cls: type[Vehicle],
    road: Road,
    speed: float | None = None,
    lane_from: str | None = None,
    lane_to: str | None = None,
    lane_id: int | None = None,
    spacing: float = 1,
) -> Vehicle:
    """``cls.create_random(road, speed, lane_from, lane_to, lane_id, spacing)``, same result."""
    kwargs = dict(speed=speed, lane_from=lane_from, lane_to=lane_to, lane_id=lane_id, spacing=spacing)
    geo = getattr(road, "geometry", None)
    if cls.create_random.__func__ is not Vehicle.create_random.__func__ or not isinstance(geo, StraightRoad):
        return cls.create_random(road, **kwargs)
    rng = road.np_random
    graph = road.network.graph
    _from = lane_from or rng.choice(list(graph.keys()))
    _to = lane_to or rng.choice(list(graph[_from].keys()))
    _id = lane_id if lane_id is not None else rng.choice(len(graph[_from][_to]))
    lane = road.network.get_lane((_from, _to, _id))
    if speed is None:
        if lane.speed_limit is not None:
            speed = rng.uniform(0.7 * lane.speed_limit, 0.8 * lane.speed_limit)
        else:
            speed = rng.uniform(Vehicle.DEFAULT_INITIAL_SPEEDS[0], Vehicle.DEFAULT_INITIAL_SPEEDS[1])
    default_spacing = 12 + 1.0 * speed
    offset = spacing * default_spacing * np.exp(-5 / 40 * len(graph[_from][_to]))
    if road.vehicles:
        x0 = float(max(v.position[0] for v in road.vehicles)) - geo.sx[geo.by_lane[lane]] + 0.0
    else:
        x0 = 3 * offset
    x0 += offset * rng.uniform(0.9, 1.1)
    return cls(road, lane.position(x0, 0), lane.heading_at(x0), speed)
