"""Exact lane geometry of a straight, axis-aligned highway-env road, as plain floats.

highway-env's ``StraightLane.local_coordinates`` computes ``np.dot(position - start, direction)``
and ``np.dot(position - start, direction_lateral)``. On a lane whose direction is exactly
``(1, 0)`` (and lateral direction ``(-0, 1)``) both dot products are exact whatever the BLAS kernel
does (products with 1 and 0 are exact, adding an exact zero is exact, FMA or not), and numpy's dot
starts its sum at ``+0.0``. Hence, bit for bit,

    longitudinal = (x - start_x) + 0.0        lateral = (y - start_y) + 0.0

(the ``+ 0.0`` turns a ``-0.0`` into ``+0.0`` as numpy's sum does). :class:`StraightRoad` only
accepts networks where this holds (one road segment of ``StraightLane`` objects pointing along +x);
for any other network the fast simulator is not used.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import StraightLane
from highway_env.road.road import RoadNetwork

_PI = float(np.pi)
_TWO_PI = 2 * np.pi


@dataclass(frozen=True, eq=False)
class StraightRoad:
    """Per-lane constants of a one-segment road of +x-aligned straight lanes (L = lanes)."""

    lanes: tuple[StraightLane, ...]  # (L,) the network's own lane objects, in graph order
    lane_indexes: tuple[tuple[str, str, int], ...]  # (L,) highway-env lane indexes
    sx: tuple[float, ...]  # lane start x [m]
    sy: tuple[float, ...]  # lane start y (the lane centre line) [m]
    length: tuple[float, ...]  # lane length [m]
    heading: float  # common lane heading (0.0) [rad]
    on_lane_lat: tuple[float, ...]  # width / 2 + 1: neighbour search's on_lane(margin=1) bound [m]
    on_lane_end: tuple[float, ...]  # length + VEHICLE_LENGTH: end of on_lane's longitudinal range [m]
    on_lane_start: tuple[float, ...]  # -VEHICLE_LENGTH: start of on_lane's longitudinal range [m]
    reach_lat: tuple[float, ...]  # 2 * width: is_reachable_from's lateral bound [m]
    after_end: tuple[float, ...]  # length - VEHICLE_LENGTH / 2: after_end's bound [m]
    forbidden: tuple[bool, ...]
    by_lane: dict  # lane object -> lane id
    index_set: frozenset  # the lane indexes of this road
    uniform: bool  # all lanes share start x and length (then s and its terms are shared too)

    @classmethod
    def of(cls, network: RoadNetwork) -> StraightRoad | None:
        """The geometry of ``network``, or None when the exactness argument above does not apply."""
        graph = network.graph
        if len(graph) != 1:
            return None
        ((_from, to_dict),) = graph.items()
        if len(to_dict) != 1:
            return None
        ((_to, lanes),) = to_dict.items()
        if not lanes or any(type(lane) is not StraightLane for lane in lanes):
            return None
        for lane in lanes:
            d, lat = lane.direction, lane.direction_lateral
            if not (d[0] == 1.0 and d[1] == 0.0 and lat[0] == 0.0 and lat[1] == 1.0 and lane.heading == 0.0):
                return None
        return cls(
            lanes=tuple(lanes),
            lane_indexes=tuple((_from, _to, k) for k in range(len(lanes))),
            sx=tuple(float(lane.start[0]) for lane in lanes),
            sy=tuple(float(lane.start[1]) for lane in lanes),
            length=tuple(float(lane.length) for lane in lanes),
            heading=float(lanes[0].heading),
            on_lane_lat=tuple(float(lane.width_at(0.0) / 2 + 1) for lane in lanes),
            on_lane_end=tuple(float(lane.length + lane.VEHICLE_LENGTH) for lane in lanes),
            on_lane_start=tuple(float(-lane.VEHICLE_LENGTH) for lane in lanes),
            reach_lat=tuple(float(2 * lane.width_at(0.0)) for lane in lanes),
            after_end=tuple(float(lane.length - lane.VEHICLE_LENGTH / 2) for lane in lanes),
            forbidden=tuple(bool(lane.forbidden) for lane in lanes),
            by_lane={lane: k for k, lane in enumerate(lanes)},
            index_set=frozenset((_from, _to, k) for k in range(len(lanes))),
            uniform=len({(float(lane.start[0]), float(lane.length)) for lane in lanes}) == 1,
        )

    def lane_id(self, lane_index) -> int | None:
        """The lane id of a highway-env lane index of this road, or None for anything else."""
        try:
            return int(lane_index[2]) if lane_index in self.index_set else None
        except TypeError:  # unhashable
            return None

    def closest_lane(self, x: float, y: float, heading: float) -> int:
        """``RoadNetwork.get_closest_lane_index(position, heading)``'s lane id, bit for bit.

        Stock computes, per lane in graph order, ``distance_with_heading`` =
        ``abs(r) + max(s - length, 0) + max(0 - s, 0) + 1.0 * |wrap_to_pi(heading - lane_heading)|``
        and takes the first argmin. The same expression is evaluated here, term by term and in
        the same order, with the exact ``s, r`` above and the one lane heading all lanes share.
        """
        angle = 1.0 * abs(((heading - self.heading + _PI) % _TWO_PI) - _PI)  # utils.wrap_to_pi
        best, best_d = 0, None
        if self.uniform:  # s, max(s - length, 0) and max(0 - s, 0) are the same for every lane
            s = x - self.sx[0] + 0.0
            a = max(s - self.length[0], 0)
            b = max(0 - s, 0)
            for k, sy in enumerate(self.sy):
                d = abs(y - sy + 0.0) + a + b + angle
                if best_d is None or d < best_d:
                    best, best_d = k, d
            return best
        for k in range(len(self.lanes)):
            s = x - self.sx[k] + 0.0
            r = y - self.sy[k] + 0.0
            d = abs(r) + max(s - self.length[k], 0) + max(0 - s, 0) + angle
            if best_d is None or d < best_d:
                best, best_d = k, d
        return best
