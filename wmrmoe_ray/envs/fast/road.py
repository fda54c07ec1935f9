"""``FastRoad``: highway-env's ``Road`` with the per-step hot paths replaced by exact equivalents.

Overridden methods (everything else, including every vehicle class, is highway-env's own):

- ``Road.act``: builds the :class:`~wmrmoe_ray.envs.fast.neighbours.LaneTable` once, then runs
  :func:`wmrmoe_ray.envs.fast.idm.act` for IDM vehicles and the vehicle's own ``act`` otherwise,
  in road order (the order matters: a vehicle's lane-change abort test reads the targets chosen by
  the vehicles before it).
- ``Road.step``: :func:`wmrmoe_ray.envs.fast.idm.step` for every vehicle (in road order; each
  update only touches its own vehicle), then highway-env's own ``handle_collisions`` on the
  broad-phase pairs of :mod:`wmrmoe_ray.envs.fast.collisions`, in stock's lexicographic order.
- ``Road.neighbour_vehicles``: the lane table's answer during ``act`` (positions are fixed then);
  stock's brute force at any other time.

The fast path applies only when it is provably the same computation; otherwise each method defers
to stock as a whole: the network must be a :class:`~wmrmoe_ray.envs.fast.geometry.StraightRoad`,
``neighbour_vehicles_connected_lanes`` off, no road objects (obstacles), every vehicle on this
road with lane indexes of it, and every vehicle's class one whose relevant methods are
highway-env's own (see :func:`kind_of`).
"""

from __future__ import annotations

from contextlib import contextmanager

import numpy as np
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import RoadObject

from wmrmoe_ray.envs.fast import idm
from wmrmoe_ray.envs.fast.collisions import candidate_pairs, reach
from wmrmoe_ray.envs.fast.geometry import StraightRoad
from wmrmoe_ray.envs.fast.neighbours import build

IDM, PLAIN, UNSUPPORTED = "idm", "plain", "unsupported"

# Methods the fast path re-implements or relies on; a class qualifies only if it inherits them.
_COMMON = {
    "clip_actions": Vehicle,
    "on_state_update": Vehicle,
    "velocity": Vehicle,
    "direction": RoadObject,
    "lane_distance_to": RoadObject,
    "handle_collisions": RoadObject,
    "_is_colliding": RoadObject,
}
_IDM = {
    "act": IDMVehicle,
    "step": IDMVehicle,
    "change_lane_policy": IDMVehicle,
    "mobil": IDMVehicle,
    "acceleration": IDMVehicle,
    "desired_gap": IDMVehicle,
    "steering_control": ControlledVehicle,
    "follow_road": ControlledVehicle,
}
_PLAIN = {"act": Vehicle, "step": Vehicle}
_KINDS: dict[type, str] = {}


def _inherits(cls: type, methods: dict[str, type]) -> bool:
    return all(getattr(cls, name, None) is getattr(base, name) for name, base in methods.items())


def kind_of(cls: type) -> str:
    """IDM (fast decision + motion), PLAIN (``Vehicle.act``/``step``: fast motion) or UNSUPPORTED."""
    kind = _KINDS.get(cls)
    if kind is None:
        if not (issubclass(cls, Vehicle) and _inherits(cls, _COMMON)):
            kind = UNSUPPORTED
        elif issubclass(cls, IDMVehicle) and _inherits(cls, _IDM):
            kind = IDM
        elif _inherits(cls, _PLAIN):
            kind = PLAIN
        else:
            kind = UNSUPPORTED
        _KINDS[cls] = kind
    return kind


class FastRoad(Road):
    """A ``Road`` whose ``act``, ``step`` and ``neighbour_vehicles`` are fast and exact."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._ctx: idm.ActContext | None = None
        self._geometry_key: object = None
        self._geometry: StraightRoad | None = None

    @classmethod
    def from_road(cls, road: Road) -> FastRoad:
        return cls(
            network=road.network,
            vehicles=road.vehicles,
            road_objects=road.objects,
            np_random=road.np_random,
            record_history=road.record_history,
            neighbour_vehicles_connected_lanes=road.neighbour_vehicles_connected_lanes,
        )

    @property
    def geometry(self) -> StraightRoad | None:
        if self._geometry_key is not self.network:
            self._geometry_key = self.network
            self._geometry = StraightRoad.of(self.network) if self.network is not None else None
        return self._geometry

    def _plan(self) -> tuple[StraightRoad, list[str]] | None:
        """The geometry and each vehicle's kind, or None where the fast path does not apply."""
        geo = self.geometry
        if geo is None or self.objects or self.neighbour_vehicles_connected_lanes:
            return None
        indexes = geo.index_set
        kinds = []
        for v in self.vehicles:
            kind = _KINDS.get(type(v)) or kind_of(type(v))
            if kind is UNSUPPORTED or v.road is not self or v.lane_index not in indexes:
                return None
            if kind is IDM and v.target_lane_index not in indexes:
                return None
            kinds.append(kind)
        return geo, kinds

    @contextmanager
    def act_phase(self, geo: StraightRoad | None = None):
        """Build the lane table for the current positions; ``neighbour_vehicles`` uses it inside."""
        geo = geo or self.geometry
        if geo is None:
            raise ValueError("this road's network is not a straight +x road; the lane table does not apply")
        vehicles = self.vehicles
        if vehicles:
            pos = np.array([v.position for v in vehicles], dtype=np.float64)
            x, y = pos[:, 0], pos[:, 1]
        else:
            x = y = np.empty(0)
        self._ctx = idm.ActContext(geo, build(vehicles, x, y, geo), vehicles)
        try:
            yield self._ctx, x.tolist(), y.tolist()
        finally:
            self._ctx = None

    def act(self) -> None:
        plan = self._plan()
        if plan is None:
            return super().act()
        geo, kinds = plan
        with self.act_phase(geo) as (ctx, xs, ys):
            for i, v in enumerate(self.vehicles):
                if kinds[i] is IDM:
                    idm.act(ctx, v, xs[i], ys[i])
                else:
                    v.act()

    def step(self, dt: float) -> None:
        plan = self._plan()
        if plan is None:
            return super().step(dt)
        geo, kinds = plan
        vehicles = self.vehicles
        for v, kind in zip(vehicles, kinds, strict=True):
            idm.step(geo, v, dt, kind is IDM)
        self._collide_pairs(dt)

    def collide(self, dt: float) -> None:
        """The collision half of ``Road.step`` (fast where the broad phase applies)."""
        if self.objects or any(kind_of(type(v)) is UNSUPPORTED for v in self.vehicles):
            vehicles = self.vehicles
            for i, vehicle in enumerate(vehicles):  # stock's pairwise loop
                for other in vehicles[i + 1 :]:
                    vehicle.handle_collisions(other, dt)
                for other in self.objects:
                    vehicle.handle_collisions(other, dt)
            return
        self._collide_pairs(dt)

    def _collide_pairs(self, dt: float) -> None:
        vehicles = self.vehicles
        if len(vehicles) < 2:
            return
        pos = np.array([v.position for v in vehicles], dtype=np.float64)
        x, y = pos[:, 0], pos[:, 1]
        speed = np.array([v.speed for v in vehicles], dtype=np.float64)
        diagonal = np.array([v.diagonal for v in vehicles], dtype=np.float64)
        for i, j in candidate_pairs(x, y, reach(diagonal, speed, x, y, dt)):
            vehicles[i].handle_collisions(vehicles[j], dt)

    def neighbour_vehicles(self, vehicle, lane_index=None):
        ctx = self._ctx
        if ctx is None:
            return super().neighbour_vehicles(vehicle, lane_index)
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        k = ctx.road.lane_id(lane_index)
        if k is None:
            return super().neighbour_vehicles(vehicle, lane_index)
        return ctx.table.front_rear(k, float(vehicle.position[0]) - ctx.road.sx[k] + 0.0, vehicle)
