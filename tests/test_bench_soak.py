"""The memory soak's growth figure and how it finds the env runners' processes."""

import json
import os

import pytest

from wmrmoe_ray.bench import soak


def test_growth_is_measured_from_the_first_sample_after_the_warmup():
    samples = [
        {"t_s": 0.0, "rss_mb": {"driver": 100.0}},
        {"t_s": 60.0, "rss_mb": {"driver": 200.0, "runner1": 50.0}},
        {"t_s": 120.0, "rss_mb": {"driver": 210.0, "runner1": None}},  # runner gone: not sampled
        {"t_s": 180.0, "rss_mb": {"driver": 204.0, "runner1": 51.0}},
    ]
    g = soak.growth(samples, warmup_s=60.0)
    assert g["driver"]["rss_start_mb"] == 200.0 and g["driver"]["rss_end_mb"] == 204.0
    assert g["driver"]["growth_pct"] == pytest.approx(2.0)
    assert g["driver"]["rss_max_mb"] == 210.0
    assert g["runner1"]["growth_pct"] == pytest.approx(2.0)
    # a process with fewer than two samples after the warmup has no figure
    assert "runner1" not in soak.growth(samples[:3], warmup_s=60.0)


def test_runner_pids_come_from_the_latest_placement(tmp_path):
    assert soak.runner_pids(tmp_path) == {}
    entries = [
        {"env_runners": [{"worker_index": 1, "pid": 11}, {"worker_index": 2, "pid": 12}]},
        {"env_runners": [{"worker_index": 1, "pid": 21}, {"worker_index": 2, "pid": 12}]},
    ]
    (tmp_path / "placement.json").write_text(json.dumps(entries))
    assert soak.runner_pids(tmp_path) == {"runner1": 21, "runner2": 12}


def test_rss_of_this_process_and_of_a_missing_one():
    assert soak.rss_mb(os.getpid()) > 1.0
    assert soak.rss_mb(2**22 + 12345) is None


def test_bad_arguments_are_refused_before_training_starts(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        soak.main(["--minutes", "5", "--out", str(tmp_path / "s")])
    assert exc.value.code == 2 and "--warmup-min" in capsys.readouterr().err
    (tmp_path / "s" / "train").mkdir(parents=True)
    with pytest.raises(SystemExit):
        soak.main(["--out", str(tmp_path / "s")])
    assert "exists" in capsys.readouterr().err
    assert not (tmp_path / "s" / "soak.jsonl").exists()


def test_a_terminated_soak_stops_its_training_child_and_reports(tmp_path, monkeypatch):
    """SIGTERM to the soak (e.g. `kill`, a job's stop) is forwarded to training, which then saves
    its checkpoint; the soak writes what it sampled instead of leaving training running."""
    import signal
    import subprocess
    import sys
    import threading

    mark = tmp_path / "child_got_sigterm"
    child_code = (
        "import signal, sys, time, pathlib\n"
        f"mark = pathlib.Path({str(mark)!r})\n"
        "signal.signal(signal.SIGTERM, lambda *a: (mark.write_text('1'), sys.exit(0)))\n"
        "time.sleep(120)\n"
    )
    real_popen = subprocess.Popen
    children = []

    def fake_popen(cmd, **kwargs):
        children.append(real_popen([sys.executable, "-c", child_code], **kwargs))
        return children[-1]

    monkeypatch.setattr(soak.subprocess, "Popen", fake_popen)
    before = signal.getsignal(signal.SIGTERM)
    timer = threading.Timer(2.0, os.kill, (os.getpid(), signal.SIGTERM))
    timer.start()
    try:
        soak.main(["--minutes", "30", "--interval-s", "60", "--out", str(tmp_path / "s")])
    finally:
        timer.cancel()
    assert children and children[0].poll() is not None  # training is not left running
    assert mark.exists()  # and it was asked to stop with SIGTERM (its checkpoint path)
    assert (tmp_path / "s" / "soak.json").exists()
    assert signal.getsignal(signal.SIGTERM) is before  # the soak's handler is removed again
