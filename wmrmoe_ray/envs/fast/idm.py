"""highway-env's IDM/MOBIL decision and kinematic update, evaluated operation for operation.

Each function below is the highway-env 1.12.1 method named in its docstring, rewritten for the
straight road of :mod:`wmrmoe_ray.envs.fast.geometry`. Equivalence rests on four rules:

1. The same IEEE operations in the same order. ``+ - * /``, comparisons, ``abs``, ``min``/``max``,
   ``%`` and ``sqrt`` are correctly rounded (or exact) and give the same bits on Python floats as on
   numpy scalars; the expressions keep highway-env's operand order and parenthesisation.
2. Every transcendental function (``tan``, ``arctan``, ``arcsin``, ``sin``, ``cos``, ``power``) and
   every 2-vector ``np.dot`` is the *same numpy call on the same scalar values* as in stock: numpy's
   SIMD (SVML) kernels and OpenBLAS' FMA dot differ from ``math.*`` and from ``a*b + c*d``, so those
   are never substituted.
3. Lane coordinates are the exact ``s = (x - start_x) + 0.0``, ``lat = (y - start_y) + 0.0``
   (geometry module); ``np.clip`` on a scalar is :func:`clip`, which mirrors numpy's
   ``min(max(x, lo), hi)`` with NaN passing through.
4. Neighbours come from :class:`~wmrmoe_ray.envs.fast.neighbours.LaneTable` (same answer as
   ``Road.neighbour_vehicles``); positions, speeds, headings and lane indexes are constant during
   ``Road.act``, so values cached per act phase (cos/sin of headings) are the ones stock recomputes.

Only ``target_lane_index`` changes during ``Road.act`` (each vehicle its own, in road order), so the
lane-change abort test reads it live; :class:`ActContext` keeps the set of vehicles whose lane index
differs from their target, the only ones that abort test can match.
"""

from __future__ import annotations

import math

import numpy as np
from highway_env.utils import do_every, not_zero, wrap_to_pi
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle

from wmrmoe_ray.envs.fast.geometry import StraightRoad
from wmrmoe_ray.envs.fast.neighbours import LaneTable

_QUARTER_PI = np.pi / 4


def clip(x, lo, hi):
    """``np.clip`` on scalars: numpy's ``_NPY_MIN(_NPY_MAX(x, lo), hi)`` (NaN passes through)."""
    if x != x:
        return x
    m = x if x > lo else lo
    return m if m < hi else hi


class ActContext:
    """What one ``Road.act`` phase reads: the lane table and per-vehicle cached kinematics."""

    __slots__ = ("_kin", "changing", "free", "road", "table")

    def __init__(self, road: StraightRoad, table: LaneTable, vehicles) -> None:
        self.road = road
        self.table = table
        self._kin: dict = {}
        self.free: dict = {}  # (v, ego) -> IDM free-road term
        self.changing: dict = {
            v: None
            for v in vehicles
            if isinstance(v, ControlledVehicle) and v.lane_index != v.target_lane_index
        }

    def kinematics(self, v) -> tuple:
        """``(velocity_x, velocity_y, direction)`` as stock's ``v.velocity`` / ``v.direction``.

        ``direction = np.array([np.cos(h), np.sin(h)])`` and ``velocity = speed * direction``
        (elementwise products), computed once per act phase.
        """
        k = self._kin.get(v)
        if k is None:
            c, s = np.cos(v.heading), np.sin(v.heading)
            speed = v.speed
            k = (speed * c, speed * s, np.array([c, s]))
            self._kin[v] = k
        return k

    def s_on(self, vehicle, lane) -> float:
        """``lane.local_coordinates(vehicle.position)[0]`` for a lane object."""
        k = self.road.by_lane.get(lane)
        if k is None:
            return lane.local_coordinates(vehicle.position)[0]
        return float(vehicle.position[0]) - self.road.sx[k] + 0.0


def desired_gap(ctx: ActContext, v, ego, front) -> float:
    """``IDMVehicle.desired_gap(ego, front, projected=True)`` with ``v``'s parameters."""
    d0 = v.DISTANCE_WANTED
    tau = v.TIME_WANTED
    ab = -v.COMFORT_ACC_MAX * v.COMFORT_ACC_MIN
    evx, evy, edir = ctx.kinematics(ego)
    fvx, fvy, _ = ctx.kinematics(front)
    dv = np.dot(np.array([evx - fvx, evy - fvy]), edir)
    root = math.sqrt(ab) if ab >= 0 else np.sqrt(ab)  # IEEE sqrt: same bits as np.sqrt
    return d0 + ego.speed * tau + ego.speed * dv / (2 * root)


def acceleration(ctx: ActContext, v, ego, front):
    """``IDMVehicle.acceleration(ego_vehicle=ego, front_vehicle=front)`` with ``v``'s parameters."""
    if not ego or not isinstance(ego, Vehicle):
        return 0
    # The free-road term depends on v's constants and ego's speed, target speed and lane only, all
    # constant during Road.act: computed once per (v, ego) pair per act phase.
    acc = ctx.free.get((v, ego))
    if acc is None:
        ego_target_speed = getattr(ego, "target_speed", 0)
        if ego.lane and ego.lane.speed_limit is not None:
            ego_target_speed = clip(ego_target_speed, 0, ego.lane.speed_limit)
        acc = v.COMFORT_ACC_MAX * (1 - np.power(max(ego.speed, 0) / abs(not_zero(ego_target_speed)), v.DELTA))
        ctx.free[(v, ego)] = acc
    if front:
        lane = ego.lane
        d = ctx.s_on(front, lane) - ctx.s_on(ego, lane)  # RoadObject.lane_distance_to
        acc -= v.COMFORT_ACC_MAX * np.power(desired_gap(ctx, v, ego, front) / not_zero(d), 2)
    return acc


def _neighbours(ctx: ActContext, v, lane: int, x: float):
    return ctx.table.front_rear(lane, x - ctx.road.sx[lane] + 0.0, v)


def mobil(ctx: ActContext, v, lane: int, x: float) -> bool:
    """``IDMVehicle.mobil(lane_index)`` for a vehicle without a route."""
    new_preceding, new_following = _neighbours(ctx, v, lane, x)
    new_following_a = acceleration(ctx, v, new_following, new_preceding)
    new_following_pred_a = acceleration(ctx, v, new_following, v)
    if new_following_pred_a < -v.LANE_CHANGE_MAX_BRAKING_IMPOSED:
        return False
    old_preceding, old_following = _neighbours(ctx, v, v.lane_index[2], x)
    self_pred_a = acceleration(ctx, v, v, new_preceding)
    self_a = acceleration(ctx, v, v, old_preceding)
    old_following_a = acceleration(ctx, v, old_following, v)
    old_following_pred_a = acceleration(ctx, v, old_following, old_preceding)
    jerk = (
        self_pred_a
        - self_a
        + v.POLITENESS * (new_following_pred_a - new_following_a + old_following_pred_a - old_following_a)
    )
    return not jerk < v.LANE_CHANGE_MIN_ACC_GAIN


def change_lane_policy(ctx: ActContext, v, x: float, y: float) -> None:
    """``IDMVehicle.change_lane_policy()``."""
    road = ctx.road
    lane_index, target = v.lane_index, v.target_lane_index
    if lane_index != target:
        if lane_index[:2] == target[:2]:
            # Stock loops over all vehicles and stops at the first match; every match has the same
            # effect and the loop has no side effects, so any match in `changing` (a superset of
            # the vehicles the condition can accept) gives the same result.
            for other in ctx.changing:
                if (
                    other is not v
                    and other.lane_index != target
                    and isinstance(other, ControlledVehicle)
                    and other.target_lane_index == target
                ):
                    d = ctx.s_on(other, v.lane) - ctx.s_on(v, v.lane)
                    d_star = desired_gap(ctx, v, v, other)
                    if 0 < d < d_star:
                        v.target_lane_index = lane_index
                        break
            if v.target_lane_index == v.lane_index:
                ctx.changing.pop(v, None)
        return
    if not do_every(v.LANE_CHANGE_DELAY, v.timer):
        return
    v.timer = 0
    k = lane_index[2]
    for side in (k - 1, k + 1):  # RoadNetwork.side_lanes order
        if not 0 <= side < len(road.lanes):
            continue
        # StraightLane.is_reachable_from(position)
        if road.forbidden[side]:
            continue
        s = x - road.sx[side] + 0.0
        lat = y - road.sy[side] + 0.0
        if not (abs(lat) <= road.reach_lat[side] and 0 <= s < road.on_lane_end[side]):
            continue
        if abs(v.speed) < 1:
            continue
        # A vehicle with a route takes MOBIL's other branch: highway-env's own code (never here).
        if v.mobil(road.lane_indexes[side]) if v.route else mobil(ctx, v, side, x):
            v.target_lane_index = road.lane_indexes[side]
            ctx.changing[v] = None


def steering_control(road: StraightRoad, v, lane: int, x: float, y: float) -> float:
    """``ControlledVehicle.steering_control(target_lane_index)`` on a straight lane.

    ``lane_next_coords`` only feeds ``heading_at``, which is constant on a straight lane.
    """
    lat = y - road.sy[lane] + 0.0
    speed = v.speed
    lateral_speed_command = -v.KP_LATERAL * lat
    heading_command = np.arcsin(clip(lateral_speed_command / not_zero(speed), -1, 1))
    heading_ref = road.heading + clip(heading_command, -_QUARTER_PI, _QUARTER_PI)
    heading_rate_command = v.KP_HEADING * wrap_to_pi(heading_ref - v.heading)
    slip_angle = np.arcsin(clip(v.LENGTH / 2 / not_zero(speed) * heading_rate_command, -1, 1))
    steering_angle = np.arctan(2 * np.tan(slip_angle))
    steering_angle = clip(steering_angle, -v.MAX_STEERING_ANGLE, v.MAX_STEERING_ANGLE)
    return float(steering_angle)


def act(ctx: ActContext, v, x: float, y: float) -> None:
    """``IDMVehicle.act()`` for the vehicle at ``(x, y)``."""
    if v.crashed:
        return
    road = ctx.road
    if x - road.sx[v.target_lane_index[2]] + 0.0 > road.after_end[v.target_lane_index[2]]:
        v.follow_road()  # past the end of the lane: highway-env's own (rare) code
        if v.lane_index != v.target_lane_index:
            ctx.changing[v] = None
        else:
            ctx.changing.pop(v, None)
    if v.enable_lane_change:
        change_lane_policy(ctx, v, x, y)
    target = v.target_lane_index[2]
    steering = clip(steering_control(road, v, target, x, y), -v.MAX_STEERING_ANGLE, v.MAX_STEERING_ANGLE)
    lane = v.lane_index[2]
    front, _ = _neighbours(ctx, v, lane, x)
    acc = acceleration(ctx, v, v, front)
    if lane != target:
        front, _ = _neighbours(ctx, v, target, x)
        acc = min(acc, acceleration(ctx, v, v, front))
    v.action = {"steering": steering, "acceleration": clip(acc, -v.ACC_MAX, v.ACC_MAX)}


def step(road: StraightRoad, v, dt: float, timer: bool) -> None:
    """``IDMVehicle.step`` (``timer=True``) or ``Vehicle.step``, with ``on_state_update``."""
    if timer:
        v.timer += dt
    action = v.action  # Vehicle.clip_actions
    if v.crashed:
        action["steering"] = 0
        action["acceleration"] = -1.0 * v.speed
    action["steering"] = float(action["steering"])
    action["acceleration"] = float(action["acceleration"])
    speed = v.speed
    if speed > v.MAX_SPEED:
        action["acceleration"] = min(action["acceleration"], 1.0 * (v.MAX_SPEED - speed))
    elif speed < v.MIN_SPEED:
        action["acceleration"] = max(action["acceleration"], 1.0 * (v.MIN_SPEED - speed))

    beta = np.arctan(1 / 2 * np.tan(action["steering"]))
    heading = v.heading
    p = v.position
    px, py = p.tolist()
    px = px + speed * np.cos(heading + beta) * dt
    py = py + speed * np.sin(heading + beta) * dt
    p[0] = px
    p[1] = py
    if v.impact is not None:
        v.position += v.impact
        v.crashed = True
        v.impact = None
        px, py = v.position.tolist()
    v.heading = heading + speed * np.sin(beta) / (v.LENGTH / 2) * dt
    v.speed = speed + action["acceleration"] * dt

    k = road.closest_lane(px, py, v.heading)  # Vehicle.on_state_update
    v.lane_index = road.lane_indexes[k]
    v.lane = road.lanes[k]
    if v.road.record_history:
        v.history.appendleft(v.create_from(v))
