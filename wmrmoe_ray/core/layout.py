"""The observation and action layout, defined once for the env, the rule expert and the planner.

Paper Sec. IV-A: the observation is the ego state ``[x, y, vx, vy, cos h, sin h]`` followed by the
``K = 4`` nearest neighbours' ``[dx, dy, dvx, dvy, cos h, sin h]`` (relative position and velocity,
absolute heading) inside the perception range, zero-padded, each feature normalised to [-1, 1] by
``norm = clip((raw - offset) / scale, -1, 1)``.

Decisions where the paper is silent (documented in docs/ENVIRONMENT.md):

- ego ``x`` is the longitudinal progress since reset (absolute x on a 10 km road carries no
  information), mapped from [0, 1000] m;
- ego ``y`` is the absolute lateral position (lane 0 is centred at y = 0, lane i at ``i * width``);
- an empty neighbour slot is all zeros: a real vehicle always has ``cos^2 h + sin^2 h = 1``, so the
  slot's presence is implied by its heading features and no presence flag is needed;
- actions are ``[a, delta]`` in [-1, 1], mapped linearly to ``accel_range`` and ``steering_range``.

This module is plain arithmetic: the helpers work on numpy arrays and torch tensors alike.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

EGO_FEATURES = ("x", "y", "vx", "vy", "cos_h", "sin_h")
NEIGHBOUR_FEATURES = ("dx", "dy", "dvx", "dvy", "cos_h", "sin_h")
FEATURES_PER_VEHICLE = 6
ACTION_DIM = 2

VEHICLE_LENGTH = 5.0  # [m] highway-env Vehicle.LENGTH
VEHICLE_WIDTH = 2.0  # [m] highway-env Vehicle.WIDTH


@dataclass(frozen=True)
class Layout:
    """Geometry and normalisation shared by the env (numpy) and the core (torch)."""

    lanes_count: int = 4
    lane_width: float = 4.0  # [m] highway-env StraightLane.DEFAULT_WIDTH
    n_neighbours: int = 4  # K in the paper
    perception_range: tuple[float, float] = (-60.0, 100.0)  # [L_min, L_max] in dx [m]
    progress_range: float = 1000.0  # [m] ego x is mapped from [0, progress_range]
    speed_scale: float = 40.0  # [m/s] ego vx is mapped from [0, speed_scale]
    accel_range: tuple[float, float] = (-5.0, 5.0)  # [m/s^2] a = -1 .. 1
    steering_range: tuple[float, float] = (-0.2, 0.2)  # [rad] delta = -1 .. 1

    # -- sizes -----------------------------------------------------------------------------
    @property
    def obs_dim(self) -> int:
        return FEATURES_PER_VEHICLE * (1 + self.n_neighbours)

    # -- lane geometry ---------------------------------------------------------------------
    @property
    def road_edges(self) -> tuple[float, float]:
        """Lateral positions [m] of the left (y small) and right road edges."""
        half = self.lane_width / 2
        return (-half, (self.lanes_count - 1) * self.lane_width + half)

    def lane_center(self, lane: Any) -> Any:
        return lane * self.lane_width

    # -- normalisation ---------------------------------------------------------------------
    def offsets_scales(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-feature ``offset`` and ``scale`` (length ``obs_dim``), ``norm = (raw-offset)/scale``."""
        y_mid = (self.lanes_count - 1) * self.lane_width / 2
        y_half = self.lanes_count * self.lane_width / 2 + self.lane_width
        half_p = self.progress_range / 2
        half_v = self.speed_scale / 2
        ego_off = [half_p, y_mid, half_v, 0.0, 0.0, 0.0]
        ego_scale = [half_p, y_half, half_v, 10.0, 1.0, 1.0]
        dx_scale = max(abs(self.perception_range[0]), abs(self.perception_range[1]))
        nb_off = [0.0] * FEATURES_PER_VEHICLE
        nb_scale = [dx_scale, self.lanes_count * self.lane_width, 20.0, 10.0, 1.0, 1.0]
        off = np.array(ego_off + nb_off * self.n_neighbours, dtype=np.float64)
        scale = np.array(ego_scale + nb_scale * self.n_neighbours, dtype=np.float64)
        return off, scale

    def to_physical(self, norm: Any) -> np.ndarray:
        """Normalised observations ``(..., obs_dim)`` -> physical units (float64), ``norm * scale + offset``
        (clipped features stay at the clip)."""
        off, scale = self.offsets_scales()
        return np.asarray(norm, dtype=np.float64) * scale + off

    def action_to_physical(self, action: Any) -> tuple[Any, Any]:
        """``[a, delta]`` in [-1, 1] -> (acceleration [m/s^2], steering [rad]) (highway-env lmap)."""
        a_lo, a_hi = self.accel_range
        s_lo, s_hi = self.steering_range
        acc = a_lo + (action[..., 0] + 1) * (a_hi - a_lo) / 2
        steer = s_lo + (action[..., 1] + 1) * (s_hi - s_lo) / 2
        return acc, steer

    def physical_to_action(self, acc: Any, steer: Any) -> tuple[Any, Any]:
        """Inverse of :meth:`action_to_physical`, without clipping."""
        a_lo, a_hi = self.accel_range
        s_lo, s_hi = self.steering_range
        return (2 * (acc - a_lo) / (a_hi - a_lo) - 1, 2 * (steer - s_lo) / (s_hi - s_lo) - 1)


DEFAULT_LAYOUT = Layout()


def efficiency_reward(speed: Any, speed_range: tuple[float, float]) -> Any:
    """The env's ``r_effi = clip(2 (v - v_min) / (v_max - v_min) - 1, -1, 1)`` of a forward speed
    (a float, a numpy array or a torch tensor), on ``speed_range = (v_min, v_max)``."""
    v_min, v_max = speed_range
    r = 2.0 * (speed - v_min) / (v_max - v_min) - 1.0
    return r.clamp(-1.0, 1.0) if hasattr(r, "clamp") else np.clip(r, -1.0, 1.0)


def present(neighbour_cos: Any, neighbour_sin: Any) -> Any:
    """Presence of a neighbour slot from its (normalised) heading features."""
    return neighbour_cos * neighbour_cos + neighbour_sin * neighbour_sin > 0.5
