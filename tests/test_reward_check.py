"""reward_check: open-loop predicted against realised reward, grouped by the ego's speed."""

import numpy as np
import pyarrow.parquet as pq
import pytest

from wmrmoe_ray.offline import reward_check, wm_check

from .conftest import write_debug_checkpoint

pytestmark = pytest.mark.usefixtures("one_thread")


def test_bins_count_every_start_point_and_the_realised_reward_is_the_envs(tmp_path, capsys):
    run = tmp_path / "run"
    (run / "checkpoint").mkdir(parents=True)
    write_debug_checkpoint(run / "checkpoint", 0.0, {"vehicles_count": 8, "duration": 3.0})
    out = tmp_path / "check"
    argv = ["--policy", str(run), "--out", str(out), "--density", "high", "--no-progress", "--bootstrap", "0"]
    assert wm_check.main([*argv, "--episodes", "2", "--min-collisions", "0", "--max-episodes", "2"]) == 0
    data = out / "heldout.parquet"
    rows = reward_check.reward_by_speed(str(run), str(data), horizon=3, stride=2, samples=2)
    table = pq.read_table(data).to_pandas()
    starts = sum(len(range(0, len(e) - 3 - 1, 2)) for _, e in table.groupby("episode"))
    assert sum(r["n"] for r in rows) == starts > 0
    realised = []
    for _, e in table.groupby("episode"):
        rew = e.sort_values("t")["reward"].to_numpy()
        realised += [rew[i + 1 : i + 4].sum() for i in range(0, len(e) - 4, 2)]
    mean = sum(r["n"] * r["realised"] for r in rows) / starts
    assert mean == pytest.approx(float(np.mean(realised)))
    assert all(np.isfinite(r["predicted"]) for r in rows)
    assert reward_check.main(["--policy", str(run), "--data", str(data), "--horizon", "3"]) == 0
    assert "| ego speed (m/s) |" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        reward_check.main(["--policy", str(tmp_path / "none"), "--data", str(data)])
