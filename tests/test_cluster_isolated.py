"""Two loopback nodes that share no disk: the worker node runs in its own mount namespace.

The worker node's processes see private tmpfs mounts over the head's temp dir, over this test
session's temporary folders (the sweep's output, the Ray home with the auth token) and over the
worker's own temp dir, so that nothing the head or the job writes there is visible to them, as on
a second machine. The package and its virtual environment stay visible (a cluster installs them on
every node). Checkpoints travel through an S3-compatible server on 127.0.0.1 (``--storage s3://``)
and, for evaluation, through Ray. The head has no CPUs, so every trial and eval actor runs on the
isolated worker node.

Needs root (``unshare -m``, ``mount -t tmpfs``); skipped elsewhere.
"""

import json
import os
import pathlib
import shlex
import shutil
import socket
import subprocess
import sys
import tempfile
import time

import pyarrow.parquet as pq
import pytest

from tests.test_cluster import _stop_nodes, _wait_for_job_agent, agent_ports, free_port

pytestmark = pytest.mark.ray

REPO = pathlib.Path(__file__).resolve().parents[1]
BIN = pathlib.Path(sys.executable).parent


def _can_isolate() -> bool:
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        return False
    probe = "mount -t tmpfs tmpfs /mnt && umount /mnt"
    return subprocess.run(["unshare", "-m", "sh", "-c", probe], capture_output=True).returncode == 0


def _wait_port(port, timeout_s=60.0):
    deadline = time.time() + timeout_s
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return
        except OSError:
            if time.time() > deadline:
                raise
            time.sleep(0.3)


def _python(env, code, timeout=180):
    proc = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=timeout
    )
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-3000:]
    return proc.stdout


@pytest.fixture(scope="module")
def isolated(tmp_path_factory):
    if not _can_isolate():
        pytest.skip("needs root with unshare -m and tmpfs mounts")
    base = tmp_path_factory.mktemp("isolated")
    home = base / "rayhome"
    home.mkdir()
    moto_port, gcs, dash = free_port(), free_port(), free_port()
    env = {
        **os.environ,
        "HOME": str(home),
        "RAY_USAGE_STATS_ENABLED": "0",
        "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}",
        "AWS_ACCESS_KEY_ID": "test",
        "AWS_SECRET_ACCESS_KEY": "test",
        "AWS_DEFAULT_REGION": "us-east-1",
        "AWS_ENDPOINT_URL": f"http://127.0.0.1:{moto_port}",
    }
    env.pop("RAY_ADDRESS", None)
    log = open(base / "moto.log", "w")  # noqa: SIM115 (closed below)
    moto = subprocess.Popen(
        [str(BIN / "moto_server"), "-H", "127.0.0.1", "-p", str(moto_port)], stdout=log, stderr=log
    )
    head_tmp = tempfile.mkdtemp(prefix="rh", dir="/tmp")
    worker_tmp = tempfile.mkdtemp(prefix="rw", dir="/tmp")

    def ray(*args, check=True, extra_env=None):
        return subprocess.run(
            [str(BIN / "ray"), *args], env={**env, **(extra_env or {})}, capture_output=True, text=True,
            check=check, timeout=180,
        )  # fmt: skip

    try:
        _wait_port(moto_port)
        _python(env, "import boto3; boto3.client('s3').create_bucket(Bucket='sweeps')")
        ray("get-auth-token", "--generate")
        token = (home / ".ray" / "auth_token").read_text().strip()
        ray(
            "start", "--head", *agent_ports(), f"--ray-client-server-port={free_port()}", f"--port={gcs}",
            "--num-cpus=0", "--node-ip-address=127.0.0.1", "--dashboard-host=127.0.0.1",
            f"--dashboard-port={dash}", "--disable-usage-stats", f"--temp-dir={head_tmp}",
        )  # fmt: skip
        # the worker node: private tmpfs over everything of this test session's on disk
        hidden = [head_tmp, str(tmp_path_factory.getbasetemp()), worker_tmp]
        start = shlex.join(
            [
                str(BIN / "ray"), "start", f"--address=127.0.0.1:{gcs}", *agent_ports(), "--num-cpus=4",
                '--resources={"rollout": 2}', "--node-ip-address=127.0.0.1", f"--temp-dir={worker_tmp}",
            ]
        )  # fmt: skip
        script = (
            "set -e\n"
            + "".join(f"mount -t tmpfs -o size=512m tmpfs {shlex.quote(d)}\n" for d in hidden)
            + f"mkdir -p {shlex.quote(str(home))}/.ray\n"
            + f"printf %s {shlex.quote(token)} > {shlex.quote(str(home))}/.ray/auth_token\n"
            + f"exec {start}\n"
        )
        proc = subprocess.run(
            ["unshare", "-m", "--propagation", "private", "sh", "-c", script],
            env=env, capture_output=True, text=True, timeout=180,
        )  # fmt: skip
        assert proc.returncode == 0, (proc.stdout + proc.stderr)[-3000:]
        worker = None
        deadline = time.time() + 120
        while worker is None and time.time() < deadline:
            out = _python(
                env,
                f"import ray, json; ray.init(address='127.0.0.1:{gcs}', logging_level='ERROR')\n"
                "print(json.dumps([n['NodeID'] for n in ray.nodes() "
                "if n['Alive'] and n['Resources'].get('CPU', 0) > 0]))\n",
            )
            found = json.loads(out.strip().splitlines()[-1])
            worker = found[0] if found else None
            if worker is None:
                time.sleep(2)
        assert worker is not None, "the isolated worker node did not register"
        _wait_for_job_agent(ray, dash)
        yield {"env": env, "gcs": gcs, "dash": dash, "worker": worker, "base": base, "head_tmp": head_tmp}
    finally:
        _stop_nodes(head_tmp, worker_tmp)
        shutil.rmtree(head_tmp, ignore_errors=True)
        shutil.rmtree(worker_tmp, ignore_errors=True)
        moto.terminate()
        moto.wait(timeout=30)
        log.close()


def test_the_worker_node_does_not_see_the_heads_files(isolated):
    probe = isolated["base"] / "written_on_the_head"
    probe.write_text("head")
    code = (
        "import os, ray, json\n"
        f"ray.init(address='127.0.0.1:{isolated['gcs']}', logging_level='ERROR')\n"
        "@ray.remote(num_cpus=1)\n"
        "def look(paths):\n"
        "    return ray.get_runtime_context().get_node_id(), [os.path.exists(p) for p in paths]\n"
        f"paths = [{str(probe)!r}, {isolated['head_tmp'] + '/session_latest'!r}, "
        f"{str(REPO / 'pyproject.toml')!r}]\n"
        "print(json.dumps(ray.get(look.remote(paths))))\n"
    )
    node, seen = json.loads(_python(isolated["env"], code).strip().splitlines()[-1])
    assert node == isolated["worker"]
    assert seen == [False, False, True]  # the head's files are not there; the installed package is


def test_a_smoke_sweep_by_job_submit_runs_on_a_node_without_the_heads_disk(isolated):
    out = isolated["base"] / "sweep"
    cmd = [
        str(BIN / "ray"), "job", "submit", "--address", f"http://127.0.0.1:{isolated['dash']}",
        "--working-dir", str(REPO), "--",
        "wmrmoe", "tune", "tune_configs/seeds.yaml", "--smoke", "--out", str(out), "--no-progress",
        "--workers", "1", "--spec-set", "runners.rollout_resource=rollout", "--storage", "s3://sweeps/isolated",
    ]  # fmt: skip
    proc = subprocess.run(cmd, env=isolated["env"], capture_output=True, text=True, timeout=1200, cwd=REPO)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
    meta = json.loads((out / "sweep.json").read_text())
    assert meta["trial_nodes"] == [isolated["worker"]], meta["trial_nodes"]
    assert meta["runner_nodes"] == [isolated["worker"]], meta["runner_nodes"]
    episodes = pq.read_table(out / "episodes.parquet").to_pydict()
    assert len(episodes["node_id"]) >= 1
    assert set(episodes["node_id"]) == {isolated["worker"]}  # the eval actors ran there too
    assert not (out / "tune").exists()  # Tune's files went to the S3 server, not the head's disk
