"""The fast simulator against highway-env's own code: env-level identity and property tests.

The long identity run (>= 20 seeds x 200 steps x 3 densities x 3 policies) is
``python -m wmrmoe_ray.bench.env --identity 20``; here a few full episodes per density.
"""

import numpy as np
import pytest
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle, LinearVehicle
from highway_env.vehicle.kinematics import Vehicle

from wmrmoe_ray.envs.config import SIMULATORS, CMDPConfig, ConfigError
from wmrmoe_ray.envs.fast import FastRoad
from wmrmoe_ray.envs.fast.collisions import candidate_pairs, reach
from wmrmoe_ray.envs.fast.geometry import StraightRoad
from wmrmoe_ray.envs.fast.identity import compare_episode
from wmrmoe_ray.envs.highway_cmdp import HighwayCMDPEnv

DT = 0.1


# -- env-level identity ----------------------------------------------------------------------
@pytest.mark.parametrize(
    "density, seed, policy",
    [
        ("low", 0, "wander"),
        ("medium", 1, "rule"),
        ("high", 2, "rule"),
        ("high", 3, "random"),
    ],
)
def test_fast_equals_stock_over_a_full_episode(density, seed, policy):
    report = compare_episode(density, seed, policy, steps=200)
    assert report.steps == 200
    assert report.identical, report.mismatches
    assert report.max_abs_diff == 0.0


def test_the_identity_check_sees_a_one_ulp_difference(monkeypatch):
    step = FastRoad.step

    def perturbed(road, dt):
        step(road, dt)
        npc = road.vehicles[1]
        npc.speed = float(np.nextafter(npc.speed, np.inf))

    monkeypatch.setattr(FastRoad, "step", perturbed)
    report = compare_episode("medium", 0, "wander", steps=3)
    assert not report.identical
    assert report.mismatches[0].startswith("step 0")
    assert any("[1]['speed']" in m for m in report.mismatches)
    assert 0.0 < report.max_abs_diff < 1e-12


def test_the_env_really_runs_the_fast_path():
    fast, stock = HighwayCMDPEnv(simulator="fast"), HighwayCMDPEnv(simulator="stock")
    fast.reset(seed=0)
    stock.reset(seed=0)
    assert isinstance(fast.road, FastRoad) and type(stock.road) is Road
    assert fast.road._plan() is not None  # no silent fallback to stock for the CMDP's vehicles
    assert fast.reset(seed=0)[1]["simulator"] == "fast"


def test_simulator_config():
    assert sorted(SIMULATORS) == ["fast", "stock"]
    assert CMDPConfig().simulator == "fast"
    with pytest.raises(ConfigError, match="simulator='quick' is unknown"):
        CMDPConfig(simulator="quick").validate()


# -- random layouts --------------------------------------------------------------------------
def _layout(rng, n, spread=40):
    """Vehicle specs with ties, vehicles between lanes, on the 1 m margin, changing lanes.

    ``spread`` 4 m slots of x: 8 makes a pile-up (collisions), 40 dense traffic (lane changes).
    """
    xs = (
        100.0
        + 4.0 * rng.integers(0, spread, size=n)
        + np.where(rng.random(n) < 0.5, 0.0, rng.uniform(-2, 2, n))
    )
    special_y = np.array([0.0, 2.0, 3.0, -3.0, 6.0, 7.0, 9.0, 12.0, 15.0, 2.0 + 1e-12, 5.0 - 1e-12])
    ys = np.where(rng.random(n) < 0.4, rng.choice(special_y, n), rng.uniform(-3.5, 15.5, n))
    specs = []
    for i in range(n):
        if i and rng.random() < 0.1:  # identical position to an earlier vehicle
            xs[i], ys[i] = xs[i - 1], ys[i - 1]
        plain = rng.random() < 0.15
        speed = (
            rng.uniform(-3.0, 35.0)
            if plain
            else rng.choice([0.0, 0.5, rng.uniform(15.0, 30.0)], p=[0.05, 0.05, 0.9])
        )
        lane = min(max(round(ys[i] / 4.0), 0), 3)
        specs.append(
            {
                "plain": plain,
                "x": float(xs[i]),
                "y": float(ys[i]),
                "heading": float(rng.normal(0.0, 0.05)),
                "speed": float(speed),
                "target": int(min(max(lane + rng.choice([-1, 0, 0, 1]), 0), 3)),
                "timer": float(rng.uniform(0.05, 1.5)),
                "crashed": bool(rng.random() < 0.05),
                "politeness": float(rng.uniform(0.0, 0.5)),
                "delta": float(rng.uniform(3.5, 4.5)),
                "time_wanted": float(rng.uniform(1.0, 2.0)),
                "action": [float(rng.uniform(-5, 5)), float(rng.uniform(-0.2, 0.2))],
            }
        )
    return specs


def _road(road_cls, specs, network=None):
    road = road_cls(network=network or RoadNetwork.straight_road_network(4, speed_limit=30))
    for s in specs:
        pos = [s["x"], s["y"]]
        if s["plain"]:
            v = Vehicle(road, pos, s["heading"], s["speed"])
            v.action = {"acceleration": s["action"][0], "steering": s["action"][1]}
        else:
            v = IDMVehicle(road, pos, s["heading"], s["speed"], timer=s["timer"])
            v.target_lane_index = (*v.lane_index[:2], s["target"])
            v.POLITENESS, v.DELTA, v.TIME_WANTED = s["politeness"], s["delta"], s["time_wanted"]
        v.crashed = s["crashed"]
        road.vehicles.append(v)
    return road


def _state(road):
    return [
        (
            v.position.tobytes(),
            float(v.heading).hex(),
            float(v.speed).hex(),
            v.lane_index,
            getattr(v, "target_lane_index", None),
            float(getattr(v, "timer", 0.0)).hex(),
            v.crashed,
            v.hit,
            None if v.impact is None else np.asarray(v.impact).tobytes(),
            {k: float(a).hex() for k, a in v.action.items()},
        )
        for v in road.vehicles
    ]


@pytest.mark.parametrize("seed", range(12))
def test_neighbour_search_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    road = _road(FastRoad, _layout(rng, 40, spread=10 if seed % 2 else 40))
    probe = Vehicle(road, [float(road.vehicles[3].position[0]), 5.0], 0.0, 20.0)  # not on the road
    lanes = [None, *road.geometry.lane_indexes]
    with road.act_phase():
        for v in [*road.vehicles, probe]:
            for lane in lanes:
                fast = road.neighbour_vehicles(v, lane)
                stock = Road.neighbour_vehicles(road, v, lane)
                assert fast[0] is stock[0] and fast[1] is stock[1], (seed, road.vehicles.index(v), lane)
    # outside the act phase it is stock's own method
    assert road._ctx is None


def test_neighbour_ties_pick_stock_winners():
    specs = _layout(np.random.default_rng(0), 6)
    for s in specs:
        s.update(x=100.0, y=4.0, plain=False)
    specs[0]["x"] = 90.0
    road = _road(FastRoad, specs)
    with road.act_phase():
        ego = road.vehicles[0]
        front, rear = road.neighbour_vehicles(ego)
        assert front is road.vehicles[-1]  # several at the same s: the last in road order
        front, rear = road.neighbour_vehicles(road.vehicles[1])
        assert front is road.vehicles[-1] and rear is road.vehicles[0]
    stock = Road.neighbour_vehicles(road, road.vehicles[1])
    assert stock == (road.vehicles[-1], road.vehicles[0])


@pytest.mark.parametrize("seed", range(8))
def test_collision_broad_phase_keeps_every_pair_stock_tests(seed):
    rng = np.random.default_rng(100 + seed)
    specs = _layout(rng, 30, spread=8)
    stock, fast = _road(Road, specs), _road(FastRoad, specs)
    vs = stock.vehicles
    x = np.array([v.position[0] for v in vs])
    y = np.array([v.position[1] for v in vs])
    bound = reach(np.array([v.diagonal for v in vs]), np.array([v.speed for v in vs]), x, y, DT)
    kept = set(candidate_pairs(x, y, bound))
    passing = {
        (i, j)
        for i in range(len(vs))
        for j in range(i + 1, len(vs))
        if not np.linalg.norm(vs[j].position - vs[i].position)
        > (vs[i].diagonal + vs[j].diagonal) / 2 + vs[i].speed * DT
    }
    assert passing and passing <= kept
    for i, vehicle in enumerate(vs):  # stock's pairwise loop
        for other in vs[i + 1 :]:
            vehicle.handle_collisions(other, DT)
    fast.collide(DT)
    assert _state(stock) == _state(fast)
    assert any(v.impact is not None for v in vs)  # the layout produced contacts


def test_collision_pairs_are_sorted_and_complete_for_infinite_bound():
    x, y = np.array([3.0, 1.0, 2.0]), np.zeros(3)
    assert candidate_pairs(x, y, np.inf) == [(0, 1), (0, 2), (1, 2)]
    assert candidate_pairs(x, y, 1.0) == [(0, 2), (1, 2)]
    assert reach(np.ones(2), np.array([1.0, np.nan]), x[:2], y[:2], DT) == np.inf


@pytest.mark.parametrize("seed", range(6))
def test_act_and_step_equal_stock_on_dense_random_traffic(seed):
    """Decisions (MOBIL, aborts, IDM), motion and collisions over 25 steps of dense random traffic."""
    rng = np.random.default_rng(200 + seed)
    specs = _layout(rng, 45, spread=20 if seed % 2 else 40)
    stock, fast = _road(Road, specs), _road(FastRoad, specs)
    for _ in range(25):
        stock.act()
        fast.act()
        assert _state(stock) == _state(fast)
        stock.step(DT)
        fast.step(DT)
        assert _state(stock) == _state(fast)


def test_the_random_traffic_exercises_lane_changes_aborts_and_crashes():
    """The layouts of the test above reach the rare branches (counted on stock)."""
    events = {"change": 0, "abort": 0, "crash": 0}
    for seed in range(6):
        rng = np.random.default_rng(200 + seed)
        road = _road(Road, _layout(rng, 45, spread=20 if seed % 2 else 40))
        for _ in range(25):
            before = [(v.lane_index, getattr(v, "target_lane_index", None), v.crashed) for v in road.vehicles]
            road.act()
            for (lane, target, _), v in zip(before, road.vehicles, strict=True):
                new = getattr(v, "target_lane_index", None)
                events["abort"] += lane != target and new == lane
                events["change"] += lane == target and new != lane
            road.step(DT)
            events["crash"] += sum(
                v.crashed and not c for (*_, c), v in zip(before, road.vehicles, strict=True)
            )
    assert min(events.values()) > 0, events


def test_closest_lane_equals_network_search():
    network = RoadNetwork.straight_road_network(4, speed_limit=30)
    geo = StraightRoad.of(network)
    rng = np.random.default_rng(7)
    xs = np.concatenate([rng.uniform(-200, 10_200, 3000), [0.0, 10_000.0, -5.0]])
    ys = np.concatenate([rng.uniform(-10, 22, 3000), [2.0, 6.0, 10.0]])
    hs = np.concatenate([rng.normal(0, 1.5, 3000), [np.pi, -np.pi, 0.0]])
    for x, y, h in zip(xs.tolist(), ys.tolist(), hs.tolist(), strict=True):
        assert geo.closest_lane(x, y, np.float64(h)) == network.get_closest_lane_index(np.array([x, y]), h)[2]


def test_unsupported_roads_and_vehicles_fall_back_to_stock():
    rotated = RoadNetwork.straight_road_network(4, angle=0.1, speed_limit=30)
    assert StraightRoad.of(rotated) is None
    specs = _layout(np.random.default_rng(3), 25)
    for s in specs:
        s["y"] = s["y"] * 0.3  # stay near the rotated lanes' start
    cases = [(rotated, None), (None, LinearVehicle)]
    for network, cls in cases:
        net_s = network or RoadNetwork.straight_road_network(4, speed_limit=30)
        net_f = network or RoadNetwork.straight_road_network(4, speed_limit=30)
        stock, fast = _road(Road, specs, net_s), _road(FastRoad, specs, net_f)
        if cls is not None:
            for road in (stock, fast):
                road.vehicles.append(cls(road, [150.0, 4.0], 0.0, 20.0))
        assert fast._plan() is None
        for _ in range(10):
            stock.act()
            fast.act()
            stock.step(DT)
            fast.step(DT)
        assert _state(stock) == _state(fast)
