"""Neighbour search by lane with sorted positions: ``Road.neighbour_vehicles``' answer in O(log N).

Stock ``Road.neighbour_vehicles(vehicle, lane)`` walks every vehicle ``v`` (road order), keeps those
with ``lane.on_lane(v.position, margin=1)`` and with ``s = lane s of vehicle``, ``s_v = lane s of v``:

- front: ``s <= s_v and (s_front is None or s_v <= s_front)`` -> the smallest ``s_v >= s``; among
  equal ``s_v`` the *last* one in road order wins (``<=`` lets later ties replace earlier ones);
- rear: ``s_v < s and (s_rear is None or s_v > s_rear)`` -> the largest ``s_v < s``; among equal
  ``s_v`` the *first* one in road order wins (``>`` keeps the earlier one).

:class:`LaneTable` holds, per lane, the ``s`` of the vehicles on that lane (the same ``on_lane`` test,
so a vehicle within 1 m of two lanes is in both, whatever its lane index or target lane), sorted
stably so that ties stay in road order. A query bisects for ``s`` and applies the two rules above
to the run of equal values next to the split, skipping the queried vehicle by identity. Positions
must not change between :func:`build` and the queries: highway-env only moves vehicles in
``Road.step``, and the table is built at the start of ``Road.act``.
"""

from __future__ import annotations

from bisect import bisect_left
from collections.abc import Sequence

import numpy as np

from wmrmoe_ray.envs.fast.geometry import StraightRoad


class LaneTable:
    """Per lane: ``s`` of the vehicles on it (ascending, ties in road order) and the vehicles."""

    __slots__ = ("members", "s")

    def __init__(self, s: list[list[float]], members: list[list[object]]) -> None:
        self.s = s
        self.members = members

    def front_rear(self, lane: int, s: float, vehicle: object) -> tuple[object | None, object | None]:
        """Stock's ``(v_front, v_rear)`` for ``vehicle`` at lane coordinate ``s`` on lane ``lane``."""
        if s != s:  # NaN: stock's comparisons are all False
            return None, None
        xs, objs = self.s[lane], self.members[lane]
        n = len(xs)
        split = bisect_left(xs, s)  # xs[:split] < s <= xs[split:]
        front = None
        j = split
        while j < n and objs[j] is vehicle:
            j += 1
        if j < n:
            value = xs[j]
            last = j
            while last + 1 < n and xs[last + 1] == value:
                last += 1
            while objs[last] is vehicle:  # terminates at j at the latest
                last -= 1
            front = objs[last]
        rear = None
        j = split - 1
        while j >= 0 and objs[j] is vehicle:
            j -= 1
        if j >= 0:
            value = xs[j]
            first = j
            while first - 1 >= 0 and xs[first - 1] == value:
                first -= 1
            while objs[first] is vehicle:  # terminates at j at the latest
                first += 1
            rear = objs[first]
        return front, rear


def build(vehicles: Sequence[object], x: np.ndarray, y: np.ndarray, road: StraightRoad) -> LaneTable:
    """The table for ``vehicles`` at positions ``(x, y)`` (N,) on ``road``.

    Membership is stock's ``on_lane(position, s, lat, margin=1)``:
    ``|lat| <= width / 2 + 1 and -VEHICLE_LENGTH <= s < length + VEHICLE_LENGTH``, with the exact
    ``s, lat`` of :mod:`wmrmoe_ray.envs.fast.geometry` (elementwise numpy subtraction rounds exactly
    like the scalar one).
    """
    s_all, members = [], []
    for k in range(len(road.lanes)):
        s = x - road.sx[k] + 0.0
        lat = y - road.sy[k] + 0.0
        on = (np.abs(lat) <= road.on_lane_lat[k]) & (road.on_lane_start[k] <= s) & (s < road.on_lane_end[k])
        idx = np.flatnonzero(on)
        order = idx[np.argsort(s[idx], kind="stable")]
        s_all.append(s[order].tolist())
        members.append([vehicles[i] for i in order.tolist()])
    return LaneTable(s_all, members)
