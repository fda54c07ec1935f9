"""results.parquet's fixed schema: typed counts, units as field metadata, columns kept on resume."""

import datetime
import math

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from wmrmoe_ray.eval.outputs import read_parquet_records
from wmrmoe_ray.rllib.results import FIELDS, write_results
from wmrmoe_ray.training import RESULT_COLUMNS


def test_every_training_column_is_in_the_schema():
    written = {"iteration", "wall_s", "steps_per_s", "time", *RESULT_COLUMNS}
    assert written == set(FIELDS), sorted(written ^ set(FIELDS))


def test_counts_are_integers_figures_floats_and_every_field_has_a_unit(tmp_path):
    now = datetime.datetime.now(datetime.UTC)
    row = {"iteration": 3.0, "env_steps": 600.0, "SR": 50.0, "AER": math.nan, "time": now, "wall_s": 1.5}
    write_results(tmp_path / "r.parquet", [row])
    table = pq.read_table(tmp_path / "r.parquet")
    assert table.schema.field("env_steps").type == pa.int64()
    assert table.schema.field("SR").type == pa.float64()
    assert table.schema.field("time").type == pa.timestamp("ms", tz="UTC")
    for field in table.schema:
        assert field.metadata[b"unit"] and field.metadata[b"description"], field.name
    got = table.to_pylist()[0]
    assert got["env_steps"] == 600 and isinstance(got["env_steps"], int)
    assert got["AER"] is None and got["learner_updates"] is None  # NaN and absent: null
    assert abs((got["time"] - now).total_seconds()) < 0.01


def test_a_column_the_first_rows_lacked_is_kept_when_a_run_resumes(tmp_path):
    old = tmp_path / "results.parquet"
    pq.write_table(pa.Table.from_pylist([{"iteration": 1.0, "env_steps": 200.0}]), old)  # an old run
    rows = [*read_parquet_records(old), {"iteration": 2.0, "env_steps": 400.0, "sync_s": 0.01}]
    write_results(old, rows)
    back = pq.read_table(old).to_pylist()
    assert [r["env_steps"] for r in back] == [200, 400]
    assert [r["sync_s"] for r in back] == [None, 0.01]
    assert set(back[0]) == set(FIELDS)


def test_a_row_with_an_unknown_column_is_refused(tmp_path):
    with pytest.raises(KeyError, match="not_a_column"):
        write_results(tmp_path / "r.parquet", [{"iteration": 1, "not_a_column": 2.0}])
    assert not (tmp_path / "r.parquet").exists()
