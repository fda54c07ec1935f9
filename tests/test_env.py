import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import wmrmoe_ray  # noqa: F401  (registers the id)
from wmrmoe_ray.envs import ENV_ID
from wmrmoe_ray.envs.highway_cmdp import HighwayCMDPEnv, nominal_density

SMALL = {"vehicles_count": 12}


def rollout(env, seed, actions):
    obs, info = env.reset(seed=seed)
    out = [(obs, info["density_measured"])]
    for a in actions:
        obs, r, term, trunc, step_info = env.step(a)
        out.append((obs, r, term, trunc, tuple(sorted(step_info.items()))))
        if term or trunc:
            break
    return out


def same(a, b):
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b)
    if isinstance(a, tuple | list):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    return a == b


@pytest.mark.parametrize("density", ["low", "medium", "high"])
def test_check_env_on_registered_id(density):
    env = gym.make(ENV_ID, density=density, **SMALL)
    check_env(env.unwrapped, skip_render_check=True)


def test_make_passes_strict_config():
    with pytest.raises(ValueError, match="vehicles_count"):
        gym.make(ENV_ID, vehicle_count=3)


def test_same_seed_same_episode_other_seed_differs():
    env = HighwayCMDPEnv(**SMALL)
    actions = np.random.default_rng(0).uniform(-1, 1, size=(60, 2)) * [1.0, 0.3]
    a = rollout(env, 7, actions)
    b = rollout(HighwayCMDPEnv(**SMALL), 7, actions)
    c = rollout(env, 8, actions)
    assert same(a, b)
    assert not same(a[0][0], c[0][0])


def test_observation_bounds_and_zero_padding():
    env = HighwayCMDPEnv(vehicles_count=2)
    obs, _ = env.reset(seed=3)
    assert obs.shape == (30,) and obs.dtype == np.float32
    assert np.all(np.abs(obs) <= 1.0)
    # at most 2 neighbours exist: slots 3 and 4 are exactly zero
    assert np.all(obs[6 + 2 * 6 :] == 0.0)
    env0 = HighwayCMDPEnv(vehicles_count=0)
    obs0, _ = env0.reset(seed=3)
    assert np.all(obs0[6:] == 0.0)
    assert obs0[4] == pytest.approx(1.0)  # ego cos h
    for _ in range(20):
        obs, *_ = env.step(env.action_space.sample())
        assert np.all(np.abs(obs) <= 1.0)


def test_neighbours_are_the_nearest_and_sorted():
    env = HighwayCMDPEnv(density="high", vehicles_count=30)
    obs, _ = env.reset(seed=5)
    _, scale = env.layout.offsets_scales()
    nb = (obs[6:] * scale[6:]).reshape(4, 6)
    dist = np.hypot(nb[:, 0], nb[:, 1])
    assert np.all(np.diff(dist) >= -1e-3)
    scene = env.scene()
    rel = scene.position - scene.ego_position
    in_range = (rel[:, 0] >= -60) & (rel[:, 0] <= 100)
    true = np.sort(np.hypot(rel[in_range, 0], rel[in_range, 1]))[:4]
    # three nearest always; the 4th slot may hold the ego-lane leader instead
    np.testing.assert_allclose(dist[:3], true[:3], atol=0.05)


def test_reward_formula():
    env = HighwayCMDPEnv(vehicles_count=0)
    env.reset(seed=0)
    a1, a2 = np.array([0.4, 0.1]), np.array([-0.2, -0.05])
    _, r1, *_, i1 = env.step(a1)
    _, r2, *_, i2 = env.step(a2)
    cfg = env.cmdp.reward
    v_min, v_max = cfg.speed_range
    for r, info, da in ((r1, i1, np.abs(a1)), (r2, i2, np.abs(a2 - a1))):
        effi = np.clip(2 * (info["speed"] - v_min) / (v_max - v_min) - 1, -1, 1)
        comf = -(cfg.w_a * da[0] + cfg.w_s * da[1])
        assert info["reward_effi"] == pytest.approx(effi)
        assert info["reward_comf"] == pytest.approx(comf)
        assert r == pytest.approx(cfg.w_e * effi + cfg.w_c * comf)
    # forward speed: the ego's speed times cos(heading), not |v|
    ego = env.vehicle
    assert i2["speed"] == pytest.approx(ego.speed * np.cos(ego.heading))


def _place_leader(env, dx, speed):
    ego, npc = env.vehicle, env.road.vehicles[1]
    npc.position = ego.position + np.array([dx, 0.0])
    npc.heading = 0.0
    npc.speed = speed
    npc.target_speed = speed
    npc.lane_index = npc.target_lane_index = ego.lane_index
    npc.lane = ego.lane
    npc.enable_lane_change = False
    return npc


def test_collision_costs_5_and_terminates_exactly_when_it_happens():
    env = HighwayCMDPEnv(vehicles_count=1)
    env.reset(seed=1)
    _place_leader(env, dx=30.0, speed=5.0)
    steps = []
    for _ in range(100):
        _, _, term, trunc, info = env.step(np.array([1.0, 0.0]))
        steps.append(info)
        if term or trunc:
            break
    assert term and not trunc
    assert all(s["cost_col"] == 0.0 and not s["crashed"] for s in steps[:-1])
    last = steps[-1]
    assert last["crashed"] and last["cost_col"] == 5.0 and last["cost_out"] == 0.0
    assert last["cost"] == pytest.approx(last["cost_drf"] + 5.0)
    assert env.vehicle.crashed


def test_departure_costs_5_and_terminates_exactly_when_the_edge_is_crossed():
    env = HighwayCMDPEnv(vehicles_count=0)
    env.reset(seed=2)
    _left, right = env.layout.road_edges
    steps, ys = [], []
    for _ in range(200):
        _, _, term, trunc, info = env.step(np.array([0.0, 0.5]))  # steer right until off the road
        steps.append(info)
        ys.append(env.vehicle.position[1])
        if term or trunc:
            break
    assert term and not trunc
    assert ys[-1] > right and all(y <= right for y in ys[:-1])
    assert all(s["cost_out"] == 0.0 for s in steps[:-1])
    assert steps[-1]["offroad"] and steps[-1]["cost_out"] == 5.0 and steps[-1]["cost_col"] == 0.0
    assert not env.vehicle.on_road  # the same event as highway-env's own on_road


def test_drf_grows_as_a_leader_gets_closer_and_is_small_when_alone():
    env = HighwayCMDPEnv(vehicles_count=1)
    env.reset(seed=4)
    npc = _place_leader(env, dx=80.0, speed=env.vehicle.speed)
    far = env.step(np.array([0.0, 0.0]))[-1]["cost_drf"]
    npc.position = env.vehicle.position + np.array([12.0, 0.0])
    near = env.step(np.array([0.0, 0.0]))[-1]["cost_drf"]
    assert 0.0 <= far < 0.05 < near
    alone = HighwayCMDPEnv(vehicles_count=0)
    alone.reset(seed=0)
    assert alone.step(np.zeros(2))[-1]["cost_drf"] < 0.01


def test_truncation_after_20_seconds_and_info_keys():
    env = HighwayCMDPEnv(vehicles_count=0)
    _obs, info = env.reset(seed=0)
    assert {"density_measured", "density_factor", "traffic", "density_rho0"} <= set(info)
    n = 0
    while True:
        _, _, term, trunc, step_info = env.step(np.array([0.0, 0.0]))
        n += 1
        if term or trunc:
            break
    assert trunc and not term and n == 200
    expected = {"cost", "cost_drf", "cost_out", "cost_col", "crashed", "offroad", "speed", "distance"}
    assert expected <= set(step_info)
    assert step_info["distance"] == pytest.approx(25.0 * 20.0, rel=1e-6)


def test_traffic_parameters_are_sampled_per_vehicle_inside_their_ranges():
    env = HighwayCMDPEnv(vehicles_count=20)
    _, info = env.reset(seed=11)
    traffic = info["traffic"]
    cfg = env.cmdp.traffic
    for name, values in traffic.items():
        lo, hi = getattr(cfg, name)
        assert len(values) == 20 and all(lo <= v <= hi for v in values)
        assert len(set(values)) == 20  # drawn per vehicle
    npcs = env.road.vehicles[1:]
    assert [v.TIME_WANTED for v in npcs] == traffic["time_wanted"]
    assert [-v.COMFORT_ACC_MIN for v in npcs] == traffic["comfort_acc_min"]
    _, info2 = env.reset(seed=12)
    assert info2["traffic"]["delta"] != traffic["delta"]


@pytest.mark.parametrize("density, factor", [("low", 0.5), ("medium", 1.0), ("high", 1.5)])
def test_measured_density_tracks_the_level(density, factor):
    env = HighwayCMDPEnv(density=density)
    measured = [env.reset(seed=100 + i)[1]["density_measured"] for i in range(12)]
    rho0 = nominal_density(4)
    assert np.mean(measured) / rho0 == pytest.approx(factor, rel=0.1)


def test_medium_density_jitters_by_at_most_ten_percent():
    env = HighwayCMDPEnv(density="medium", vehicles_count=5)
    factors = [env.reset(seed=i)[1]["density_factor"] for i in range(30)]
    assert min(factors) >= 0.9 and max(factors) <= 1.1 and np.std(factors) > 0.02


def test_bad_actions_are_refused():
    env = HighwayCMDPEnv(vehicles_count=0)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="2 finite numbers"):
        env.step(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="2 finite numbers"):
        env.step(np.array([0.1, 0.2, 0.3]))
