"""The prepared GPU benchmark runs end to end on CPU with a tiny preset (no GPU needed)."""

import json

import pytest

from wmrmoe_ray.bench import gpu


@pytest.mark.ray
def test_gpu_script_runs_on_cpu_with_the_debug_preset_and_writes_every_figure(tmp_path):
    out = tmp_path / "gpu.json"
    rc = gpu.main(["--device", "cpu", "--preset", "debug", "--quick", "--out", str(out)])
    assert rc == 0
    record = json.loads(out.read_text())
    assert record["device"] == "cpu" and record["preset"] == "debug"
    figures = {(f["kernel"], f["batch"]) for f in record["planner"]}
    assert figures == {(k, b) for k in ("fused", "compiled") for b in (1, 2)}
    for f in record["planner"]:
        assert f["median_ms"] > 0 and f["floor_ms"] > 0 and f["planner_over_floor"] > 0
        assert 0 < f["fraction_of_peak"] < 2
    assert record["learner"]["updates_per_s"] > 0, record["learner"]
    assert record["learner"]["device"] == "cpu"


def test_gpu_script_refuses_bad_input_before_measuring(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        gpu.main(["--device", "cpu", "--batches", "0", "--out", str(tmp_path / "x.json")])
    assert exc.value.code == 2
    assert "--batches" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        gpu.main(["--device", "cpu", "--preset", "nope", "--out", str(tmp_path / "x.json")])
    assert not (tmp_path / "x.json").exists()
