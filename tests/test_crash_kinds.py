"""The collision taxonomy of recorded trajectories (offline/crash_kinds.py)."""

import numpy as np
import pytest

from wmrmoe_ray.offline.crash_kinds import KINDS, classify, crash_kinds, main

DT = 0.1


def scene(ego_v, ego_y, other_x0, other_v, other_y, steps=20):
    """Poses of the ego (x from 0 at ego_v) and one struck car, plus a far-away bystander; ``*_y``
    are functions of the step giving each car's lateral position."""
    t = np.arange(steps)
    ego = np.stack([ego_v * DT * t, [ego_y(k) for k in t], np.zeros(steps)], 1)
    struck = np.stack([other_x0 + other_v * DT * t, [other_y(k) for k in t], np.zeros(steps)], 1)
    far = np.stack([500.0 + 20 * DT * t, np.full(steps, 12.0), np.zeros(steps)], 1)
    return ego, np.stack([far, struck], 1)


def lane(y):
    return lambda k: y


def change(y0, y1, start, steps=8):
    return lambda k: y0 + (y1 - y0) * min(max(k - start, 0) / steps, 1.0)


@pytest.mark.parametrize(
    ("args", "kind", "closing"),
    [
        ((30.0, lane(0.0), 30.0, 20.0, lane(0.0)), KINDS[0], 10.0),  # into a slower car ahead
        ((20.0, lane(0.0), -30.0, 30.0, lane(0.0)), KINDS[1], 10.0),  # a faster car from behind
        ((25.0, change(0.0, 4.0, 10), 2.0, 25.0, lane(4.0)), KINDS[2], 0.0),  # ego moves over
        ((25.0, lane(4.0), 2.0, 25.0, change(0.0, 4.0, 10)), KINDS[3], 0.0),  # the other moves over
    ],
)
def test_each_kind_is_told_apart(args, kind, closing):
    ego, others = scene(*args)
    row = classify(ego, others, lookback=10)
    assert row["kind"] == kind
    assert row["vehicle"] == 1  # the struck car, not the bystander
    assert row["closing_speed"] == pytest.approx(closing, abs=1e-6)
    assert row["ego_speed"] == pytest.approx(args[0], abs=1e-6)


def test_a_rear_end_is_not_called_a_lane_change_when_the_ego_changed_lanes_long_before():
    # the ego changed lanes 2 s before the collision, then ran into the car ahead in its new lane
    ego, others = scene(30.0, change(0.0, 4.0, 0, steps=5), 40.0, 20.0, lane(4.0), steps=40)
    assert classify(ego, others, lookback=10)["kind"] == KINDS[0]
    # a look-back that reaches before the change calls it the ego's lane change
    assert classify(ego, others, lookback=39)["kind"] == KINDS[2]


def test_the_cli_reads_eval_records_and_names_a_missing_recording(tmp_path, capsys):
    import pyarrow as pa
    import pyarrow.parquet as pq

    crashed_ego, crashed_others = scene(30.0, lane(0.0), 30.0, 20.0, lane(0.0))
    safe_ego, safe_others = scene(25.0, lane(0.0), 100.0, 25.0, lane(0.0))
    trajs = [
        {"density_level": "medium", "seed": 1, "episode": 0, "ego": crashed_ego.tolist(),
         "others": crashed_others.tolist(), "shielded": [False] * 20},
        {"density_level": "medium", "seed": 2, "episode": 1, "ego": safe_ego.tolist(),
         "others": safe_others.tolist(), "shielded": [False] * 20},
    ]  # fmt: skip
    eps = [
        {"density_level": "medium", "seed": 1, "crashed": True},
        {"density_level": "medium", "seed": 2, "crashed": False},
    ]
    pq.write_table(pa.Table.from_pylist(trajs), tmp_path / "trajectories.parquet")
    pq.write_table(pa.Table.from_pylist(eps), tmp_path / "episodes.parquet")
    result = crash_kinds([str(tmp_path)])
    assert result["recorded_episodes"] == 2 and result["collisions"] == 1
    assert result["kinds"][KINDS[0]]["collisions"] == 1
    assert result["kinds"][KINDS[0]]["closing_speed"] == pytest.approx(10.0)
    assert main([str(tmp_path), "--json", str(tmp_path / "k.json")]) == 0
    assert "rear-end" in capsys.readouterr().out and (tmp_path / "k.json").exists()
    missing = tmp_path / "none"
    assert main([str(missing)]) == 2
    assert "--record-trajectories" in capsys.readouterr().err
