"""Collision broad phase for ``Road.step``: the pairs stock's pairwise loop could act on, in its order.

Stock ``Road.step`` calls ``vehicles[i].handle_collisions(vehicles[j], dt)`` for every ``i < j``
(lexicographic order). For a pair that fails ``RoadObject._is_colliding``'s spherical pre-check,

    ||p_j - p_i|| > (diag_i + diag_j) / 2 + speed_i * dt,

``_is_colliding`` returns ``(False, False, 0)`` and ``handle_collisions`` changes nothing. The only
writes it makes (``impact``, ``crashed``, ``hit``) do not feed back into any pair's test, and
``impact`` is overwritten by later pairs, so applying ``handle_collisions`` to a superset of the
passing pairs, in lexicographic order, leaves every vehicle exactly as the full loop does.

The superset: with ``reach = max diag + max(max speed, 0) * dt + margin``, every pair's threshold is
at most ``reach - margin``, and ``||d|| >= max(|dx|, |dy|)``; a pair with ``|dx| > reach`` or
``|dy| > reach`` fails the pre-check. ``margin`` (1 cm plus 1e-9 of the largest coordinate)
covers the rounding of the norm, the threshold and the coordinate differences, which is below
1e-12 m for coordinates under 10 km. Non-finite inputs disable the shortcut (all pairs).
"""

from __future__ import annotations

import math

import numpy as np


def reach(diagonal: np.ndarray, speed: np.ndarray, x: np.ndarray, y: np.ndarray, dt: float) -> float:
    """The broad-phase distance bound (see module docstring); ``inf`` when anything is not finite."""
    if diagonal.size == 0:
        return 0.0
    scale = max(float(np.max(np.abs(x))), float(np.max(np.abs(y))))
    bound = float(np.max(diagonal)) + max(float(np.max(speed)), 0.0) * abs(dt)
    value = bound + 0.01 + 1e-9 * scale
    return value if math.isfinite(value) else math.inf


def candidate_pairs(x: np.ndarray, y: np.ndarray, bound: float) -> list[tuple[int, int]]:
    """All ``(i, j)``, ``i < j``, with ``|x_j - x_i| <= bound`` and ``|y_j - y_i| <= bound``, sorted.

    A sweep over x-sorted positions: O(N log N + pairs). ``bound = inf`` yields every pair.
    """
    n = x.shape[0]
    if not math.isfinite(bound):
        return [(i, j) for i in range(n) for j in range(i + 1, n)]
    order = np.argsort(x, kind="stable")
    xs = x[order]
    ends = np.searchsorted(xs, xs + bound, side="right").tolist()
    order_l = order.tolist()
    y_l = y.tolist()
    pairs = []
    for a in range(n):
        i = order_l[a]
        yi = y_l[i]
        for b in range(a + 1, ends[a]):
            j = order_l[b]
            if abs(y_l[j] - yi) <= bound:
                pairs.append((i, j) if i < j else (j, i))
    pairs.sort()
    return pairs
