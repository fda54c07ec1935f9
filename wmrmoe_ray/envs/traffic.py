"""Randomised IDM/MOBIL traffic: highway-env's IDMVehicle with per-vehicle, per-episode parameters."""

from __future__ import annotations

from typing import Any

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle

from wmrmoe_ray.envs.config import TrafficConfig

TRAFFIC_PARAMETERS = (
    "target_speed",
    "delta",
    "time_wanted",
    "comfort_acc_max",
    "comfort_acc_min",
    "politeness",
)


class RandomisedIDMVehicle(IDMVehicle):
    """An IDMVehicle whose IDM/MOBIL constants are instance attributes drawn from ranges.

    highway-env reads them as ``self.DELTA``, ``self.TIME_WANTED`` ...; instance attributes shadow
    the class constants, so the dynamics code is highway-env's own.
    """

    def sample_parameters(self, rng: np.random.Generator, cfg: TrafficConfig) -> dict[str, float]:
        """Draw every parameter from ``cfg`` with ``rng`` (the env's seeded generator)."""
        values = {name: float(rng.uniform(*getattr(cfg, name))) for name in TRAFFIC_PARAMETERS}
        self.target_speed = values["target_speed"]
        self.DELTA = values["delta"]
        self.TIME_WANTED = values["time_wanted"]
        self.COMFORT_ACC_MAX = values["comfort_acc_max"]
        self.COMFORT_ACC_MIN = -values["comfort_acc_min"]
        self.POLITENESS = values["politeness"]
        return values


def summarise(samples: list[dict[str, float]]) -> dict[str, Any]:
    """Every sampled value, per parameter, in vehicle order (for the episode record)."""
    return {name: [s[name] for s in samples] for name in TRAFFIC_PARAMETERS}
