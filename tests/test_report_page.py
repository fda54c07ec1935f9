"""Recorded trajectories, the replay GIF and the static report page (opened in headless Chromium)."""

import json
import pathlib
import shutil
import subprocess

import pyarrow.parquet as pq
import pytest
from PIL import Image

from wmrmoe_ray.cli.main import main
from wmrmoe_ray.report import html as page
from wmrmoe_ray.report.replay import ReplayError, load_episode, render_gif
from wmrmoe_ray.rllib.results import write_results

from .conftest import write_debug_checkpoint

ROOT = pathlib.Path(__file__).resolve().parents[1]
CHROMIUM = next(
    (b for b in ("chromium-headless-shell", "chromium", "chromium-browser") if shutil.which(b)), None
)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A debug checkpoint evaluated with the rule safety layer, 3 episodes, the first 2 recorded."""
    base = tmp_path_factory.mktemp("recorded")
    (base / "run").mkdir()
    ckpt = write_debug_checkpoint(base / "run", 0.0, {})
    out = base / "eval"
    argv = ["eval", "--policy", str(ckpt), "--safety-layer", "rule", "--density", "medium", "--episodes", "3"]
    argv += ["--record-trajectories", "2", "--workers", "1", "--env-set", "duration=4", "--out", str(out)]
    assert main([*argv, "--no-progress"]) == 0
    return out


@pytest.mark.ray
def test_the_recorded_poses_follow_every_step_and_the_shield_flags_match_the_records(recorded):
    traj = pq.read_table(recorded / "trajectories.parquet").to_pylist()
    episodes = {r["episode"]: r for r in pq.read_table(recorded / "episodes.parquet").to_pylist()}
    assert sorted(t["episode"] for t in traj) == [0, 1]  # only the first 2 of 3
    assert "trajectory" not in pq.read_table(recorded / "episodes.parquet").column_names
    for t in traj:
        ep = episodes[t["episode"]]
        assert t["seed"] == ep["seed"]
        assert len(t["ego"]) == len(t["others"]) == len(t["shielded"]) == ep["steps"] + 1  # reset + steps
        # the per-step shield flags average to the episode's shielded share (the first pose has none)
        assert sum(t["shielded"][1:]) / ep["steps"] == pytest.approx(ep["policy_shielded"])
        xs = [p[0] for p in t["ego"]]
        assert xs[-1] > xs[0]  # the ego drove forward
    run = json.loads((recorded / "run.json").read_text())
    assert run["trajectories"]["episodes"] == 2 and run["trajectories"]["bytes"] > 0


@pytest.mark.ray
def test_the_replay_has_one_frame_per_recorded_pose(recorded, tmp_path):
    traj = load_episode(recorded, 1, "medium")
    n = render_gif(traj, tmp_path / "r.gif")
    with Image.open(tmp_path / "r.gif") as gif:
        assert gif.n_frames == n == len(traj["ego"])
    with pytest.raises(ReplayError, match="not recorded"):
        load_episode(recorded, 2)
    assert main(["report", "replay", str(recorded), "--episode", "0", "--out", str(tmp_path / "c.gif")]) == 0
    with Image.open(tmp_path / "c.gif") as gif:
        assert gif.n_frames == len(load_episode(recorded, 0)["ego"])


def _training_run(directory):
    rows = []
    for i in range(1, 41):
        rows.append(
            {
                "iteration": i,
                "env_steps": 250 * i,
                "episodes": 2 * i,
                "SR": 50 + i,
                "AER": 10 + i,
                "AEC": 5 - 0.1 * i,
            }
        )
    directory.mkdir()
    write_results(directory / "results.parquet", rows)
    return directory


@pytest.mark.ray
def test_the_report_page_renders_in_headless_chromium(recorded, tmp_path):
    run = _training_run(tmp_path / "train")
    out = tmp_path / "page"
    held = page.build([recorded, ROOT / "results" / "idm-mobil-8-bank0", run], out, bin_steps=2000)
    assert (
        len(held["evaluations"]) == 2
        and held["curves"] == ["curve-2.png"]
        and held["replays"] == ["replay-0.gif"]
    )
    text = (out / "index.html").read_text()
    assert "IDM-MOBIL (the rule expert alone)" in text and "replay-0.gif" in text and "curve-2.png" in text
    with Image.open(out / "replay-0.gif") as gif:
        assert gif.n_frames == len(load_episode(recorded, 0)["ego"])
    if CHROMIUM is None:
        pytest.skip("no headless Chromium here (apt-get install chromium-headless-shell)")
    shot = tmp_path / "shot.png"
    cmd = [
        CHROMIUM,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        f"--screenshot={shot}",
        "--window-size=1200,1600",
    ]
    proc = subprocess.run([*cmd, (out / "index.html").as_uri()], capture_output=True, text=True, timeout=120)
    assert shot.exists(), proc.stderr[-2000:]
    with Image.open(shot) as img:
        colours = img.convert("RGB").getcolors(maxcolors=1 << 20)
    assert colours is not None and len(colours) > 50  # text, table, curve and replay: far from blank


def test_a_directory_with_nothing_to_show_is_refused(tmp_path):
    with pytest.raises(page.HtmlError, match="no evaluation"):
        page.build([tmp_path], tmp_path / "out")
    assert main(["report", "html", str(tmp_path), "--out", str(tmp_path / "out")]) == 2
