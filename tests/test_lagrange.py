import math

import pytest

from wmrmoe_ray.core.lagrange import Lagrange, LagrangeConfig
from wmrmoe_ray.core.strict_config import ConfigError, from_mapping


def test_cost_above_budget_raises_lambda_below_lowers_it():
    lag = Lagrange(LagrangeConfig(budget=1.0, init=0.5, lr=0.1))
    m = lag.update(3.0)
    assert lag.value == pytest.approx(0.5 + 0.1 * 2.0)
    assert m["lagrange/lambda"] == lag.value and m["lagrange/violation"] == pytest.approx(2.0)
    before = lag.value
    lag.update(0.5)
    assert lag.value == pytest.approx(before - 0.1 * 0.5)
    before = lag.value
    lag.update(1.0)  # on the budget: no change
    assert lag.value == before


def test_lambda_never_below_zero_and_capped():
    lag = Lagrange(LagrangeConfig(budget=2.0, init=0.05, lr=1.0, max_value=3.0))
    for _ in range(5):
        lag.update(0.0)
        assert lag.value >= 0.0
    assert lag.value == 0.0
    for _ in range(10):
        lag.update(100.0)
    assert lag.value == 3.0


def test_update_is_gradient_descent_on_l_lag():
    # dL_lag/dlambda = d - J_c; one step of size lr against that gradient
    cfg = LagrangeConfig(budget=0.7, init=2.0, lr=0.03)
    lag = Lagrange(cfg)
    jc = 1.9
    grad = cfg.budget - jc
    lag.update(jc)
    assert lag.value == pytest.approx(2.0 - cfg.lr * grad)
    assert lag.loss(jc) == pytest.approx(lag.value * (cfg.budget - jc))


def test_state_round_trip():
    lag = Lagrange(LagrangeConfig(init=0.2, lr=0.05))
    for c in (2.0, 3.0, 0.1):
        lag.update(c)
    other = Lagrange(LagrangeConfig(init=0.2, lr=0.05))
    other.load_state_dict(lag.state_dict())
    assert other.value == lag.value and other.updates == lag.updates == 3
    lag.update(5.0)
    other.update(5.0)
    assert other.value == lag.value


def test_rejects_bad_input():
    lag = Lagrange()
    with pytest.raises(ValueError):
        lag.update(math.nan)
    with pytest.raises(ValueError):
        lag.load_state_dict({"value": -1.0})
    with pytest.raises(ConfigError, match="lr"):
        from_mapping(LagrangeConfig, {"lr": 0.0})
    with pytest.raises(ConfigError, match="budget"):
        from_mapping(LagrangeConfig, {"budjet": 1.0})
