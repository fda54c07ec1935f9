"""The schema of a training run's ``results.parquet``: one row per iteration, every column typed,
with its unit and meaning as Parquet field metadata.

Counts are integers, figures floats, ``time`` the UTC wall-clock time the row was made. The schema
is fixed, so a column added to it after a run started is written (empty for the earlier rows) when
the run is resumed, never dropped; a row with a key the schema lacks is refused.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

# name -> (type, unit, description); "int" columns are counts, "float" figures
FIELDS: dict[str, tuple[str, str, str]] = {
    "time": ("timestamp", "UTC", "wall-clock time the row was made"),
    "iteration": ("int", "1", "training iteration (RLlib's training_iteration)"),
    "wall_s": ("float", "s", "seconds since the run started, summed over resumes"),
    "env_steps": ("int", "env steps", "env steps sampled so far"),
    "learner_updates": ("int", "updates", "learner updates so far"),
    "steps_per_s": ("float", "env steps/s", "env steps of this iteration per second of it"),
    "SR": ("float", "%", "success rate of the training episodes finished this iteration (empty: none did)"),
    "AER": ("float", "return", "mean return of this iteration's finished training episodes"),
    "AEC": ("float", "cost", "mean episode cost of this iteration's finished training episodes"),
    "AS": ("float", "m/s", "mean ego speed of this iteration's finished training episodes"),
    "ATD": ("float", "m", "mean travelled distance of this iteration's finished training episodes"),
    "crash": ("float", "fraction", "share of this iteration's finished episodes ending in a collision"),
    "departure": ("float", "fraction", "share of this iteration's finished episodes leaving the road"),
    "episodes": ("int", "episodes", "training episodes finished so far"),
    "w_rl": ("float", "fraction", "router weight of the RL expert, mean over planned steps"),
    "w_memory": ("float", "fraction", "router weight of the GMM memory expert"),
    "w_rule": ("float", "fraction", "router weight of the rule expert"),
    "elite_rl": ("float", "fraction", "RL expert's share of the final elites (the router's target)"),
    "elite_memory": ("float", "fraction", "GMM memory expert's share of the final elites"),
    "elite_rule": ("float", "fraction", "rule expert's share of the final elites"),
    "uncertainty": ("float", "1", "the router's uncertainty U_t, mean over planned steps"),
    "feasible_frac": ("float", "fraction", "share of planned steps with a feasible plan"),
    "shielded": ("float", "fraction", "share of steps the safety layer replaced (0 without one)"),
    "planned_frac": ("float", "fraction", "share of steps the planner chose the action"),
    "lambda": ("float", "1", "the cost Lagrange multiplier"),
    "wm_loss": ("float", "nats", "world-model loss of the last update"),
    "wm_cost_mae": ("float", "cost", "world-model cost head's mean absolute error"),
    "actor_loss": ("float", "1", "RL expert's actor loss"),
    "critic_loss": ("float", "1", "RL expert's critic loss"),
    "router_loss": ("float", "1", "router distillation loss"),
    "skipped_updates": ("int", "updates", "updates skipped for a non-finite loss in this iteration"),
    "runner_restarts": ("int", "restarts", "env runner processes restarted by Ray, so far"),
    "staged_episodes": ("int", "episodes", "unfinished episodes staged on the driver"),
    "replay_steps": ("int", "env steps", "env steps held by the replay buffer"),
    "replay_bytes_per_step": ("float", "B", "replay bytes per stored env step"),
    "sample_s": ("float", "s", "the driver's wait for fragments this iteration"),
    "learn_s": ("float", "s", "learner time this iteration"),
    "ingest_s": ("float", "s", "the driver's time taking this iteration's fragments in"),
    "sync_s": ("float", "s", "the driver's time of this iteration's weight sync"),
    "updates_this_iter": ("int", "updates", "learner updates this iteration"),
    "iter_s": ("float", "s", "wall time of this iteration"),
    "sampling_utilisation": (
        "float",
        "fraction",
        "share of the run's wall time the driver waited for samples",
    ),
    "learning_utilisation": ("float", "fraction", "share of the run's wall time spent learning"),
    "runner_utilisation": ("float", "fraction", "share of the runners' time spent inside sample()"),
}


def schema() -> Any:
    import pyarrow as pa

    types = {"int": pa.int64(), "float": pa.float64(), "timestamp": pa.timestamp("ms", tz="UTC")}
    return pa.schema(
        [
            pa.field(name, types[kind], nullable=True, metadata={"unit": unit, "description": text})
            for name, (kind, unit, text) in FIELDS.items()
        ]
    )


def _cell(kind: str, value: Any) -> Any:
    if value is None:
        return None
    if kind == "timestamp":
        return value
    value = float(value)
    if math.isnan(value):
        return None
    return round(value) if kind == "int" else value


def typed_rows(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """``rows`` with every value typed for the schema (NaN and absent: null); unknown keys refused."""
    out = []
    for row in rows:
        extra = sorted(set(row) - set(FIELDS))
        if extra:
            raise KeyError(f"results row has columns the schema lacks: {extra} (add them to FIELDS)")
        out.append({name: _cell(kind, row.get(name)) for name, (kind, _, _) in FIELDS.items()})
    return out


def write_results(path: Path, rows: list[dict[str, Any]]) -> None:
    """Write ``rows`` to ``path`` atomically with the fixed schema."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from wmrmoe_ray.eval.outputs import atomic_write

    table = pa.Table.from_pylist(typed_rows(rows), schema=schema())
    atomic_write(path, lambda tmp: pq.write_table(table, tmp))
