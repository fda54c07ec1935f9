"""The normalised observation vector (layout in :mod:`wmrmoe_ray.core.layout`)."""

from __future__ import annotations

import numpy as np

from wmrmoe_ray.core.layout import FEATURES_PER_VEHICLE, Layout
from wmrmoe_ray.envs.scene import Scene


def raw_observation(scene: Scene, layout: Layout, x0: float) -> np.ndarray:
    """Unnormalised features: ego ``[x - x0, y, vx, vy, cos, sin]`` + K nearest neighbours.

    Neighbours are the K closest other vehicles (Euclidean distance of centres) whose longitudinal
    offset lies inside ``layout.perception_range``, sorted by distance; ties keep simulator order.
    Empty slots are 0.

    One deviation from plain K-nearest: the leader in the ego's lane (the closest vehicle ahead
    within ``lane_width / 2 + 1 m`` of the centre of the lane nearest the ego) is always among the K;
    it replaces the K-th nearest when it is not already in. Reason: with plain K-nearest, vehicles
    alongside in the other lanes can hide a slow leader ahead, and no policy can brake for what it
    is not shown (IDM-MOBIL crashed so in 2 of 40 high-density episodes, seeds 1010 and 1016).
    """
    k = layout.n_neighbours
    out = np.zeros(FEATURES_PER_VEHICLE * (1 + k), dtype=np.float64)
    ev = scene.ego_velocity
    ch, sh = np.cos(scene.ego_heading), np.sin(scene.ego_heading)
    out[:6] = (scene.ego_position[0] - x0, scene.ego_position[1], ev[0], ev[1], ch, sh)
    if scene.position.shape[0]:
        rel = scene.position - scene.ego_position
        lo, hi = layout.perception_range
        idx = np.flatnonzero((rel[:, 0] >= lo) & (rel[:, 0] <= hi))
        if idx.size:
            dist2 = (rel[idx] ** 2).sum(axis=1)
            order = np.argsort(dist2, kind="stable")
            nearest = idx[order[:k]]
            leader = _ego_lane_leader(rel[idx], scene.ego_position[1], layout)
            if leader >= 0 and k > 0 and idx[leader] not in nearest:
                nearest[-1] = idx[leader]  # the leader is farther than every other slot
            vel = scene.velocity[nearest]
            block = np.empty((nearest.size, FEATURES_PER_VEHICLE))
            block[:, 0:2] = rel[nearest]
            block[:, 2:4] = vel - ev
            block[:, 4] = np.cos(scene.heading[nearest])
            block[:, 5] = np.sin(scene.heading[nearest])
            out[6 : 6 + block.size] = block.ravel()
    return out


def normalise(raw: np.ndarray, layout: Layout) -> np.ndarray:
    """``clip((raw - offset) / scale, -1, 1)``; empty neighbour slots stay exactly 0."""
    off, scale = layout.offsets_scales()
    norm = np.clip((raw - off) / scale, -1.0, 1.0)
    return norm.astype(np.float32)


def _ego_lane_leader(rel: np.ndarray, ego_y: float, layout: Layout) -> int:
    """Row of ``rel`` holding the closest vehicle ahead in the ego's lane, or -1."""
    w = layout.lane_width
    lane = min(max(round(ego_y / w), 0), layout.lanes_count - 1)
    y = ego_y + rel[:, 1]
    ahead = (rel[:, 0] >= 0.0) & (np.abs(y - lane * w) <= w / 2 + 1.0)
    if not ahead.any():
        return -1
    rows = np.flatnonzero(ahead)
    return int(rows[np.argmin(rel[rows, 0])])
