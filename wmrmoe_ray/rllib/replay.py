"""Sequence replay for the world model: a ring of per-step rows, sampled as (B, T) windows.

Plain numpy (no Ray, no RLlib episode objects): RLlib's ``EpisodeReplayBuffer`` keeps whole
``SingleAgentEpisode`` objects, infos dicts included, at about a kilobyte per step; this keeps one
row of fixed-shape columns per step (about 200 bytes with the plan traces).

Rows follow the world model's convention (DreamerV3): row t holds ``obs_t``, the action taken
*before* it (``prev_action``, zeros at an episode start), the reward and cost received on arriving
at it, ``cont = 0`` if ``obs_t`` is terminal, and ``is_first``. Episodes are committed whole
(:meth:`add_episode`), so a sampled window that runs past an episode's end continues into the next
stored episode with ``is_first = 1`` there (the RSSM resets), and never across the ring's write
position, where the newest and oldest data meet.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

CORE_COLUMNS: dict[str, tuple[tuple[int, ...], Any]] = {
    "reward": ((), np.float32),
    "cost": ((), np.float32),
    "cont": ((), np.float32),
    "is_first": ((), np.bool_),
}


class SequenceReplay:
    """A fixed-capacity ring of rows with named columns.

    ``columns`` maps extra column names to ``(shape, dtype)``; ``obs`` and ``prev_action`` are
    given by ``obs_dim`` and ``action_dim``.
    """

    def __init__(
        self,
        capacity: int,
        obs_dim: int,
        action_dim: int,
        columns: Mapping[str, tuple[tuple[int, ...], Any]] | None = None,
        seed: int = 0,
    ) -> None:
        if capacity < 2:
            raise ValueError(f"replay capacity {capacity} is too small; use at least the batch length T")
        spec: dict[str, tuple[tuple[int, ...], Any]] = {
            "obs": ((obs_dim,), np.float32),
            "prev_action": ((action_dim,), np.float32),
            **CORE_COLUMNS,
            **dict(columns or {}),
        }
        self.capacity = int(capacity)
        self.spec = spec
        self.data = {k: np.zeros((self.capacity, *shape), dtype=dt) for k, (shape, dt) in spec.items()}
        self.size = 0
        self.ptr = 0  # next row to write
        self.episodes_added = 0
        self.steps_added = 0
        self.rng = np.random.default_rng(seed)

    # -- writing -------------------------------------------------------------------------
    def add_episode(self, rows: Mapping[str, np.ndarray]) -> None:
        """Append one whole episode (or a whole chunk starting with ``is_first``): ``(n, ...)``."""
        missing = set(self.spec) - set(rows)
        if missing:
            raise KeyError(f"episode rows lack columns {sorted(missing)}")
        n = len(rows["obs"])
        if n == 0:
            return
        if not bool(np.asarray(rows["is_first"])[0]):
            raise ValueError("an episode's first row must have is_first = True")
        if n > self.capacity:
            rows = {k: np.asarray(v)[-self.capacity :] for k, v in rows.items()}
            rows["is_first"] = np.asarray(rows["is_first"]).copy()
            rows["is_first"][0] = True
            n = self.capacity
        idx = (self.ptr + np.arange(n)) % self.capacity
        for key in self.spec:
            value = np.asarray(rows[key])
            if value.shape[0] != n:
                raise ValueError(f"column {key!r} has {value.shape[0]} rows, obs has {n}")
            self.data[key][idx] = value
        self.ptr = int((self.ptr + n) % self.capacity)
        self.size = min(self.size + n, self.capacity)
        if self.size == self.capacity:
            # the oldest row may now be the middle of an overwritten episode: make it a start
            self.data["is_first"][self.ptr] = True
            self.data["prev_action"][self.ptr] = 0.0
        self.episodes_added += 1
        self.steps_added += n

    # -- reading -------------------------------------------------------------------------
    def __len__(self) -> int:
        return self.size

    def can_sample(self, batch_length: int) -> bool:
        return self.size >= batch_length

    def sample(
        self,
        batch_size: int,
        batch_length: int,
        cost_fraction: float = 0.0,
        cost_threshold: float = 1.0,
        recent_fraction: float = 0.0,
        recent_steps: int = 0,
    ) -> dict[str, np.ndarray]:
        """``batch_size`` windows of ``batch_length`` consecutive rows: arrays ``(B, T, ...)``.

        Each window starts at a uniformly drawn row; it starts a new sequence there
        (``is_first`` set on its first row, as the RSSM has no state from before it).

        Cost-prioritised replay: ``round(cost_fraction * batch_size)`` of the windows are instead
        placed around a uniformly drawn row whose cost is ``>= cost_threshold`` (a collision, a
        road departure, a near miss), at a uniformly drawn position inside the window; these rows
        are rare (about one per crashed episode), and a cost head fitted on uniform windows
        predicts too little cost just before them (docs/TRAINING.md). With no such row stored, all
        windows are uniform.

        Recency-mixed replay: the next ``round(recent_fraction * batch_size)`` windows lie wholly
        inside the newest ``recent_steps`` rows (all stored rows if fewer), so data from the current
        policy makes up a fixed share of each batch however much older data the ring holds
        (docs/decisions/0010).
        """
        if not self.can_sample(batch_length):
            raise ValueError(f"replay holds {self.size} rows, fewer than one window of {batch_length}")
        # valid starts: windows inside [oldest, newest] without wrapping over ptr
        oldest = self.ptr if self.size == self.capacity else 0
        last_start = self.size - batch_length  # largest valid offset (relative to oldest)
        offsets = self.rng.integers(0, last_start + 1, size=batch_size)
        n_cost = round(cost_fraction * batch_size)
        if n_cost > 0:
            rows = np.flatnonzero(self.data["cost"][: self.size] >= cost_threshold)
            events = np.sort((rows - oldest) % self.capacity)  # offsets relative to oldest
            if events.size:
                ev = events[self.rng.integers(0, events.size, size=n_cost)]
                pos = self.rng.integers(0, batch_length, size=n_cost)  # the event's place in the window
                offsets[:n_cost] = np.clip(ev - pos, 0, last_start)
        n_recent = min(round(recent_fraction * batch_size), batch_size - n_cost)
        if n_recent > 0 and recent_steps > 0:
            first_recent = max(0, last_start - max(recent_steps - batch_length, 0))
            offsets[n_cost : n_cost + n_recent] = self.rng.integers(
                first_recent, last_start + 1, size=n_recent
            )
        starts = (oldest + offsets) % self.capacity
        idx = (starts[:, None] + np.arange(batch_length)[None, :]) % self.capacity
        out = {k: v[idx] for k, v in self.data.items()}
        out["is_first"] = out["is_first"].copy()
        out["is_first"][:, 0] = True
        return out

    @property
    def nbytes(self) -> int:
        return int(sum(v.nbytes for v in self.data.values()))

    @property
    def bytes_per_step(self) -> float:
        return self.nbytes / self.capacity

    # -- checkpointing -------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        n = self.size
        oldest = self.ptr if n == self.capacity else 0
        order = (oldest + np.arange(n)) % self.capacity
        return {
            "capacity": self.capacity,
            "rows": {k: v[order].copy() for k, v in self.data.items()},
            "episodes_added": self.episodes_added,
            "steps_added": self.steps_added,
            "rng": self.rng.bit_generator.state,
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        rows = state["rows"]
        n = len(rows["obs"])
        if n > self.capacity:
            raise ValueError(f"checkpointed replay has {n} rows, more than capacity {self.capacity}")
        for key in self.spec:
            if key not in rows:
                raise KeyError(f"checkpointed replay lacks column {key!r}")
            self.data[key][:n] = rows[key]
        self.size, self.ptr = n, n % self.capacity
        self.episodes_added = int(state["episodes_added"])
        self.steps_added = int(state["steps_added"])
        self.rng.bit_generator.state = state["rng"]
