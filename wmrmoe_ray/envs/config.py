"""Configuration of the highway CMDP (paper Sec. IV, DESIGN section 3).

Frozen dataclasses with units next to each field; :meth:`CMDPConfig.from_dict` is strict (an unknown
key is an error naming the nearest valid key) and :meth:`validate` says how to fix a bad value.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from wmrmoe_ray.core.layout import Layout
from wmrmoe_ray.core.strict_config import (
    ConfigError,
    check_interval,
    check_range,
    from_mapping,
    to_dict,
)

DENSITY_LEVELS = {"low": 0.5, "medium": 1.0, "high": 1.5}
"""Named density levels as multiples of the nominal density rho0 (paper Sec. V-B)."""


@dataclass(frozen=True)
class RewardConfig:
    """``r = w_e r_effi + w_c r_comf`` (eqs. reward_total, reward_effi, reward_comfort)."""

    w_e: float = 1.0  # efficiency weight
    w_c: float = 1.0  # comfort weight
    w_a: float = 0.2  # weight of |delta a| (normalised action units per step)
    w_s: float = 1.0  # weight of |delta steering| (normalised action units per step)
    speed_range: tuple[float, float] = (10.0, 30.0)  # [v_min, v_max] of r_effi [m/s]

    def validate(self) -> None:
        for name in ("w_e", "w_c", "w_a", "w_s"):
            check_range(f"reward.{name}", getattr(self, name), 0.0)
        check_interval("reward.speed_range", self.speed_range, 0.0, 60.0)
        if self.speed_range[0] == self.speed_range[1]:
            raise ConfigError("reward.speed_range must have v_min < v_max, e.g. [20, 35].")


@dataclass(frozen=True)
class CostConfig:
    """``c = c_DRF + c_out + c_col`` (eq. cost_total) with our own documented dynamic risk field.

    DRF = road-edge term + vehicle term (see wmrmoe_ray/envs/risk.py):
    edge:    A_edge * sum_edges exp(-d_edge^2 / (2 sigma_edge^2)), d_edge = distance of the ego's
             centre to each road edge [m];
    vehicle: A_veh * sum_i exp(-gx_i^2 / (2 sigma_x,i^2) - dy_i^2 / (2 sigma_y^2)), with the
             longitudinal bumper gap gx_i = max(|dx_i| - L, 0) and a spread that grows with ego speed
             and closing speed: sigma_x,i = sigma_x0 + k_speed * v_ego + k_closing * max(closing_i, 0).
    """

    c_out: float = 5.0  # road departure penalty (paper: 5.0)
    c_col: float = 5.0  # collision penalty (paper: 5.0)
    edge_amplitude: float = 0.5
    edge_sigma: float = 0.6  # [m]
    vehicle_amplitude: float = 1.0
    sigma_x0: float = 2.0  # [m]
    k_speed: float = 0.2  # [s] spread per m/s of ego speed
    k_closing: float = 0.5  # [s] spread per m/s of closing speed
    sigma_y: float = 1.0  # [m]

    def validate(self) -> None:
        for name in ("c_out", "c_col", "edge_amplitude", "vehicle_amplitude", "k_speed", "k_closing"):
            check_range(f"cost.{name}", getattr(self, name), 0.0)
        for name in ("edge_sigma", "sigma_x0", "sigma_y"):
            check_range(f"cost.{name}", getattr(self, name), 0.0, lo_open=True)


@dataclass(frozen=True)
class TrafficConfig:
    """Per-vehicle, per-episode IDM/MOBIL parameter ranges (uniform). ANCHORS: highway-env."""

    target_speed: tuple[float, float] = (21.0, 24.0)  # IDM v0 [m/s]
    delta: tuple[float, float] = (3.5, 4.5)  # IDM exponent
    time_wanted: tuple[float, float] = (1.0, 2.0)  # IDM time headway T [s]
    comfort_acc_max: tuple[float, float] = (2.5, 3.5)  # IDM a [m/s^2]
    comfort_acc_min: tuple[float, float] = (4.0, 6.0)  # IDM |b| [m/s^2]
    politeness: tuple[float, float] = (0.0, 0.5)  # MOBIL p

    def validate(self) -> None:
        check_interval("traffic.target_speed", self.target_speed, 0.0, 40.0)
        check_interval("traffic.delta", self.delta, 0.5, 10.0)
        check_interval("traffic.time_wanted", self.time_wanted, 0.1, 5.0)
        check_interval("traffic.comfort_acc_max", self.comfort_acc_max, 0.1, 10.0)
        check_interval("traffic.comfort_acc_min", self.comfort_acc_min, 0.1, 10.0)
        check_interval("traffic.politeness", self.politeness, 0.0, 1.0)


@dataclass(frozen=True)
class CMDPConfig:
    """The highway CMDP: 4 lanes, 10 Hz, 20 s, continuous ``[a, delta]``."""

    density: str | float = "medium"  # low | medium | high, or a multiple of rho0 in (0, 3]
    medium_jitter: float = 0.1  # medium = rho0 * U[1 - j, 1 + j] per episode (paper: +-10 %)
    lanes_count: int = 4
    vehicles_count: int = 50  # NPCs per episode (highway-env highway-v0 default)
    duration: float = 20.0  # [s] episode length (paper: 20 s)
    policy_frequency: int = 10  # [Hz] control (paper: 10 Hz)
    simulation_frequency: int = 10  # [Hz] simulation (10 Hz: one simulation step per action)
    ego_speed: float = 25.0  # [m/s] ego spawn speed (highway-env default)
    ego_spacing: float = 2.0  # highway-env ego_spacing
    perception_range: tuple[float, float] = (-60.0, 100.0)  # [L_min, L_max] [m]
    accel_range: tuple[float, float] = (-5.0, 5.0)  # [m/s^2]
    steering_range: tuple[float, float] = (-0.2, 0.2)  # [rad]
    density_window: float = 500.0  # [m] window ahead of the ego where density is measured
    simulator: str = "fast"  # "fast" (same trajectories as highway-env, ~8x faster) | "stock"
    reward: RewardConfig = field(default_factory=RewardConfig)
    cost: CostConfig = field(default_factory=CostConfig)
    traffic: TrafficConfig = field(default_factory=TrafficConfig)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None = None, **overrides: Any) -> CMDPConfig:
        merged = {**dict(data or {}), **overrides}
        return from_mapping(cls, merged)

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)

    def replace(self, **changes: Any) -> CMDPConfig:
        return CMDPConfig.from_dict({**self.to_dict(), **changes})

    def validate(self) -> None:
        density_factor(self.density)  # raises ConfigError on a bad value
        check_range("medium_jitter", self.medium_jitter, 0.0, 0.5)
        check_range("lanes_count", self.lanes_count, 2, 8)
        check_range("vehicles_count", self.vehicles_count, 0, 200)
        check_range("duration", self.duration, 0.0, 600.0, lo_open=True)
        check_range("policy_frequency", self.policy_frequency, 1, 100)
        check_range("simulation_frequency", self.simulation_frequency, 1, 100)
        if self.simulation_frequency % self.policy_frequency:
            raise ConfigError(
                f"simulation_frequency={self.simulation_frequency} must be a multiple of "
                f"policy_frequency={self.policy_frequency}."
            )
        check_range("ego_speed", self.ego_speed, 0.0, 40.0)
        check_range("ego_spacing", self.ego_spacing, 0.0, 10.0, lo_open=True)
        lo, hi = self.perception_range
        if not lo < 0 < hi:
            raise ConfigError(
                f"perception_range={list(self.perception_range)} must be [L_min < 0, L_max > 0] "
                "in metres, e.g. [-60, 100]."
            )
        for name in ("accel_range", "steering_range"):
            a, b = getattr(self, name)
            if not a < 0 < b:
                raise ConfigError(f"{name}={[a, b]} must be [negative, positive], e.g. [-5, 5].")
        check_range("density_window", self.density_window, 50.0, 5000.0)
        if self.simulator not in SIMULATORS:
            raise ConfigError(f"simulator={self.simulator!r} is unknown; choose one of {sorted(SIMULATORS)}.")

    # -- derived (never written back) ------------------------------------------------------
    @property
    def steps_per_episode(self) -> int:
        return round(self.duration * self.policy_frequency)

    def layout(self) -> Layout:
        return Layout(
            lanes_count=self.lanes_count,
            perception_range=self.perception_range,
            accel_range=self.accel_range,
            steering_range=self.steering_range,
        )


SIMULATORS = {"stock", "fast"}
"""Simulation cores selectable by ``CMDPConfig.simulator``: ``"stock"`` = highway-env's own road,
``"fast"`` = :mod:`wmrmoe_ray.envs.fast` (the same trajectories bit for bit, see docs/FAST_SIM.md)."""


def density_factor(density: str | float) -> float:
    """Nominal multiple of rho0 for a density level name or a float, or raise ConfigError."""
    if isinstance(density, str):
        if density in DENSITY_LEVELS:
            return DENSITY_LEVELS[density]
        try:
            value = float(density)
        except ValueError:
            raise ConfigError(
                f"density={density!r} is unknown; use one of low, medium, high, "
                "or a multiple of rho0 such as 0.75."
            ) from None
        return density_factor(value)
    if isinstance(density, bool) or not isinstance(density, int | float):
        raise ConfigError(f"density must be low, medium, high or a number, got {density!r}.")
    check_range("density", float(density), 0.0, 3.0, lo_open=True)
    return float(density)


def density_label(density: str | float) -> str:
    """A stable name for a density setting (used as a key in summaries)."""
    if isinstance(density, str) and density in DENSITY_LEVELS:
        return density
    return f"{density_factor(density):g}x"


__all__ = [
    "DENSITY_LEVELS",
    "SIMULATORS",
    "CMDPConfig",
    "ConfigError",
    "CostConfig",
    "RewardConfig",
    "TrafficConfig",
    "density_factor",
    "density_label",
]
