"""Our dynamic risk field ``c_DRF`` (the cited DRF paper's equations are not available).

Two Gaussian terms, parameters in :class:`wmrmoe_ray.envs.config.CostConfig`:

- road edges: ``A_edge * sum_e exp(-d_e^2 / (2 sigma_edge^2))`` with ``d_e`` the lateral distance of
  the ego's centre to edge ``e``;
- vehicles inside the perception range:
  ``A_veh * sum_i exp(-gx_i^2 / (2 sigma_x,i^2) - dy_i^2 / (2 sigma_y^2))`` with the bumper gap
  ``gx_i = max(|dx_i| - L, 0)``, the lateral centre offset ``dy_i`` and the longitudinal spread
  ``sigma_x,i = sigma_x0 + k_speed * v_ego + k_closing * max(closing_i, 0)``, where ``closing_i`` is
  the rate at which the longitudinal gap shrinks (ego faster than a leader, a follower faster than
  the ego).

The field is 0 far from everything, ``A_veh`` per vehicle at bumper contact in the same lane, and
about ``A_edge`` with the ego's centre on an edge line.
"""

from __future__ import annotations

import numpy as np

from wmrmoe_ray.core.layout import VEHICLE_LENGTH, Layout
from wmrmoe_ray.envs.config import CostConfig
from wmrmoe_ray.envs.scene import Scene


def edge_risk(ego_y: float, layout: Layout, cfg: CostConfig) -> float:
    left, right = layout.road_edges
    d = np.array([ego_y - left, right - ego_y])
    return float(cfg.edge_amplitude * np.exp(-(d**2) / (2 * cfg.edge_sigma**2)).sum())


def vehicle_risk(scene: Scene, layout: Layout, cfg: CostConfig) -> float:
    if scene.position.shape[0] == 0:
        return 0.0
    rel = scene.position - scene.ego_position
    dx, dy = rel[:, 0], rel[:, 1]
    lo, hi = layout.perception_range
    near = (dx >= lo) & (dx <= hi)
    if not near.any():
        return 0.0
    dx, dy = dx[near], dy[near]
    dvx = scene.velocity[near, 0] - scene.ego_velocity[0]
    closing = np.maximum(-np.sign(dx) * dvx, 0.0)
    sigma_x = cfg.sigma_x0 + cfg.k_speed * max(scene.ego_speed, 0.0) + cfg.k_closing * closing
    gx = np.maximum(np.abs(dx) - VEHICLE_LENGTH, 0.0)
    field = np.exp(-(gx**2) / (2 * sigma_x**2) - dy**2 / (2 * cfg.sigma_y**2))
    return float(cfg.vehicle_amplitude * field.sum())


def drf_cost(scene: Scene, layout: Layout, cfg: CostConfig) -> float:
    return edge_risk(float(scene.ego_position[1]), layout, cfg) + vehicle_risk(scene, layout, cfg)
