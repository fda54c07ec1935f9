import pytest

from wmrmoe_ray.core.strict_config import ConfigError
from wmrmoe_ray.envs.config import CMDPConfig, density_factor, density_label


def test_defaults_are_the_paper_settings():
    cfg = CMDPConfig()
    assert cfg.lanes_count == 4
    assert cfg.policy_frequency == 10 and cfg.simulation_frequency == 10
    assert cfg.steps_per_episode == 200
    assert cfg.cost.c_out == 5.0 and cfg.cost.c_col == 5.0


def test_unknown_key_names_the_nearest_valid_one():
    with pytest.raises(ConfigError, match=r"unknown config key 'vehicle_count'.*'vehicles_count'"):
        CMDPConfig.from_dict({"vehicle_count": 20})


def test_unknown_nested_key_is_named_with_its_path():
    with pytest.raises(ConfigError, match=r"'reward\.w_x'"):
        CMDPConfig.from_dict({"reward": {"w_x": 1.0}})


@pytest.mark.parametrize(
    "data, match",
    [
        ({"vehicles_count": -1}, "vehicles_count=-1 is out of range"),
        ({"lanes_count": 1}, "lanes_count=1 is out of range"),
        ({"duration": 0}, "duration"),
        ({"simulation_frequency": 15}, "multiple of policy_frequency"),
        ({"accel_range": [1, 5]}, "accel_range"),
        ({"reward": {"speed_range": [30, 10]}}, "ordered"),
        ({"traffic": {"politeness": [0.0, 2.0]}}, r"traffic\.politeness\[1\]"),
        ({"cost": {"sigma_y": 0.0}}, r"cost\.sigma_y"),
        ({"vehicles_count": "many"}, "must be an integer"),
        ({"simulator": "warp"}, "simulator='warp' is unknown"),
    ],
)
def test_out_of_range_and_bad_types_raise(data, match):
    with pytest.raises(ConfigError, match=match):
        CMDPConfig.from_dict(data)


def test_density_levels_and_multiples():
    assert density_factor("low") == 0.5
    assert density_factor("medium") == 1.0
    assert density_factor("high") == 1.5
    assert density_factor(0.75) == 0.75
    assert density_label(0.75) == "0.75x"
    with pytest.raises(ConfigError, match="density='extreme' is unknown"):
        density_factor("extreme")
    with pytest.raises(ConfigError, match="out of range"):
        density_factor(5.0)


def test_replace_is_strict_and_round_trips():
    cfg = CMDPConfig().replace(vehicles_count=10, reward={"w_c": 0.5})
    assert cfg.vehicles_count == 10 and cfg.reward.w_c == 0.5
    assert CMDPConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ConfigError):
        cfg.replace(nonsense=1)
