"""A sweep whose checkpoints live in S3 (an S3-compatible server started on 127.0.0.1): no node's
disk holds them; the final checkpoints are downloaded for evaluation."""

import json
import os
import pathlib
import socket
import subprocess
import sys
import time

import pyarrow.parquet as pq
import pytest

pytestmark = pytest.mark.ray

REPO = pathlib.Path(__file__).resolve().parents[1]
BIN = pathlib.Path(sys.executable).parent


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def s3(tmp_path):
    port = _free_port()
    log = open(tmp_path / "moto.log", "w")  # noqa: SIM115 (closed below)
    server = subprocess.Popen(
        [str(BIN / "moto_server"), "-H", "127.0.0.1", "-p", str(port)], stdout=log, stderr=log
    )
    env = {
        **os.environ,
        "AWS_ACCESS_KEY_ID": "test",
        "AWS_SECRET_ACCESS_KEY": "test",
        "AWS_DEFAULT_REGION": "us-east-1",
        "AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}",
        "RAY_USAGE_STATS_ENABLED": "0",
    }
    env.pop("RAY_ADDRESS", None)
    try:
        deadline = time.time() + 60
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                if time.time() > deadline:
                    raise
                time.sleep(0.3)
        make = "import boto3; boto3.client('s3').create_bucket(Bucket='sweeps')"
        subprocess.run([sys.executable, "-c", make], env=env, check=True, timeout=60)
        yield env
    finally:
        server.terminate()
        server.wait(timeout=30)
        log.close()


def test_a_smoke_sweep_keeps_its_checkpoints_in_s3(s3, tmp_path):
    out = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "wmrmoe_ray.cli", "tune", "tune_configs/seeds.yaml", "--smoke"]
    cmd += ["--out", str(out), "--storage", "s3://sweeps/smoke", "--no-progress", "--workers", "1"]
    proc = subprocess.run(cmd, env=s3, cwd=REPO, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
    assert not (out / "tune").exists()  # nothing of Tune's on the local disk
    listing = (
        "import pyarrow.fs as f, json\n"
        "fs, _ = f.FileSystem.from_uri('s3://sweeps/smoke')\n"
        "infos = fs.get_file_info(f.FileSelector('sweeps/smoke', recursive=True))\n"
        "print(json.dumps([i.path for i in infos]))\n"
    )
    found = subprocess.run([sys.executable, "-c", listing], env=s3, capture_output=True, text=True)
    assert found.returncode == 0, found.stderr[-2000:]
    paths = json.loads(found.stdout)
    assert any(p.endswith("wmrmoe_manifest.json") for p in paths)
    assert any(p.endswith("wmrmoe_policy.pt") for p in paths)
    meta = json.loads((out / "sweep.json").read_text())
    assert len(meta["trials"]) == 2 and not meta["failed_trials"]
    for trial in meta["trials"]:  # evaluated from the downloaded final checkpoint
        assert trial["checkpoint"].startswith(str(out / "checkpoints"))
    assert len(pq.read_table(out / "episodes.parquet")) == 4  # 2 trials x 2 episodes
