"""From RLlib episode chunks to replay rows, and per-episode metrics.

Env runners return chunks of ongoing episodes (same ``id_``, growing ``t_started``). Rows are staged
per episode and committed to the :class:`~wmrmoe_ray.rllib.replay.SequenceReplay` when the episode
ends, so stored episodes are contiguous (see replay.py for the row convention).

A continuation chunk's first observation is the previous chunk's last one: its row is already
staged (without a trace, since no action had been taken from it yet) and receives the chunk's first
trace instead of a duplicate row.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

from wmrmoe_ray.core.agent import TRACE_COLUMNS
from wmrmoe_ray.rllib.replay import SequenceReplay

TRACE_KEYS = tuple(f"trace_{k}" for k in TRACE_COLUMNS)


def replay_columns() -> dict[str, tuple[tuple[int, ...], Any]]:
    return {f"trace_{k}": (shape, np.float32) for k, shape in TRACE_COLUMNS.items()}


class EpisodeStager:
    """Collects chunk rows per episode id until the episode is done."""

    def __init__(self, replay: SequenceReplay, gamma_c: float) -> None:
        self.replay = replay
        self.gamma_c = gamma_c
        self._staged: dict[str, dict[str, list[np.ndarray]]] = {}
        self._source: dict[str, Any] = {}  # episode id -> the env runner that sampled it
        self.finished: list[dict[str, float]] = []

    def add_chunks(self, chunks: Iterable[Any], source: Any = None) -> int:
        """Stage every chunk (sampled by env runner ``source``, if known); returns the number of env
        steps they add."""
        steps = 0
        for ep in chunks:
            steps += self._add(ep)
            if ep.id_ in self._staged:
                self._source[ep.id_] = source
        return steps

    def drop_source(self, source: Any) -> int:
        """Drop the staged, unfinished episodes of env runner ``source`` (it died: they never end);
        returns how many. Nothing of them reaches the replay, so no episode is committed half."""
        ids = [i for i, s in self._source.items() if s == source and i in self._staged]
        for i in ids:
            del self._staged[i]
            del self._source[i]
        return len(ids)

    def pop_finished(self) -> list[dict[str, float]]:
        out, self.finished = self.finished, []
        return out

    @property
    def staged_episodes(self) -> int:
        return len(self._staged)

    def _add(self, ep: Any) -> int:
        n = len(ep)
        obs = np.asarray(ep.get_observations(), dtype=np.float32)
        infos = ep.get_infos()
        if n > 0:
            actions = np.asarray(ep.get_actions(), dtype=np.float32).reshape(n, -1)
            rewards = np.asarray(ep.get_rewards(), dtype=np.float32).reshape(n)
            traces = {k: np.asarray(ep.get_extra_model_outputs(k), dtype=np.float32) for k in TRACE_KEYS}
        else:
            actions = np.zeros((0, self.replay.spec["prev_action"][0][0]), np.float32)
            rewards = np.zeros(0, np.float32)
            traces = {}
        rows = self._staged.get(ep.id_)
        first_chunk = rows is None
        if first_chunk:
            if ep.t_started != 0:  # the start of this episode was never seen: skip it
                return n
            rows = {k: [] for k in self.replay.spec}
            self._staged[ep.id_] = rows
            start = 0
        else:
            start = 1
            if n > 0:  # the staged last row now gets the trace of the decision taken from it
                for key in TRACE_KEYS:
                    rows[key][-1] = traces[key][0]
        trace_zero = {
            k: np.zeros(shape, np.float32)
            for k, (shape, _) in self.replay.spec.items()
            if k.startswith("trace_")
        }
        for i in range(start, n + 1):
            rows["obs"].append(obs[i])
            rows["is_first"].append(np.bool_(i == 0))
            if i == 0:
                rows["prev_action"].append(np.zeros(actions.shape[1], np.float32))
                rows["reward"].append(np.float32(0.0))
                rows["cost"].append(np.float32(0.0))
            else:
                rows["prev_action"].append(actions[i - 1])
                rows["reward"].append(rewards[i - 1])
                rows["cost"].append(np.float32(infos[i].get("cost", 0.0)))
            terminal = i == n and ep.is_terminated
            rows["cont"].append(np.float32(0.0 if terminal else 1.0))
            for key in trace_zero:
                rows[key].append(traces[key][i] if i < n else trace_zero[key])
        if ep.is_done:
            batch = {k: np.stack(v) for k, v in rows.items()}
            self.replay.add_episode(batch)
            del self._staged[ep.id_]
            self._source.pop(ep.id_, None)
            disc = self.gamma_c ** np.arange(len(batch["cost"]) - 1)
            self.finished.append(
                {
                    "steps": float(len(batch["cost"]) - 1),
                    "cost": float(batch["cost"].sum()),
                    "discounted_cost": float((disc * batch["cost"][1:]).sum()),
                }
            )
        return n
