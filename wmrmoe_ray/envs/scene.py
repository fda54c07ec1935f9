"""A snapshot of the simulator state as arrays: what the observation, cost and metrics read.

Built once per env step so that the observation, the risk field and the density measurement do
not walk highway-env's vehicle objects again (and so a faster simulator only has to fill arrays).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Scene:
    """Ego state and the other vehicles' states; N = number of other vehicles."""

    ego_position: np.ndarray  # (2,) [m]
    ego_heading: float  # [rad]
    ego_speed: float  # [m/s]
    position: np.ndarray  # (N, 2) [m]
    heading: np.ndarray  # (N,) [rad]
    speed: np.ndarray  # (N,) [m/s]

    @property
    def ego_velocity(self) -> np.ndarray:
        return self.ego_speed * np.array([np.cos(self.ego_heading), np.sin(self.ego_heading)])

    @property
    def velocity(self) -> np.ndarray:
        """(N, 2) velocities; highway-env's ``Vehicle.velocity = speed * direction``."""
        return self.speed[:, None] * np.stack([np.cos(self.heading), np.sin(self.heading)], axis=1)


def scene_from_road(road, ego) -> Scene:
    """Read a :class:`Scene` from highway-env objects (the ego excluded from the others)."""
    others = [v for v in road.vehicles if v is not ego]
    n = len(others)
    position = np.empty((n, 2))
    heading = np.empty(n)
    speed = np.empty(n)
    for i, v in enumerate(others):
        position[i] = v.position
        heading[i] = v.heading
        speed[i] = v.speed
    return Scene(
        ego_position=np.array(ego.position, dtype=np.float64),
        ego_heading=float(ego.heading),
        ego_speed=float(ego.speed),
        position=position,
        heading=heading,
        speed=speed,
    )
