"""A real two-node Ray cluster on loopback (token auth on), `ray job submit`, and sweep resume."""

import contextlib
import json
import os
import pathlib
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request

import pyarrow.parquet as pq
import pytest

pytestmark = pytest.mark.ray

REPO = pathlib.Path(__file__).resolve().parents[1]
BIN = pathlib.Path(sys.executable).parent


def _stop_nodes(*temp_dirs, grace_s=20.0):
    """Stop the Ray processes of the nodes started with these ``--temp-dir`` folders, and no others.

    ``ray stop --force`` would stop every Ray cluster on the machine (a training run beside the
    suite included); every process of a node names its temp dir on its command line.
    """
    marks = [str(d) for d in temp_dirs]

    def ours():
        pids = []
        for proc in pathlib.Path("/proc").iterdir():
            if not proc.name.isdigit() or int(proc.name) == os.getpid():
                continue
            try:
                cmd = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if any(m in cmd for m in marks):
                pids.append(int(proc.name))
        return pids

    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid in ours():
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, sig)
        deadline = time.time() + grace_s
        while time.time() < deadline and ours():
            time.sleep(0.5)
    left = ours()
    assert not left, f"Ray processes of {marks} still running after SIGKILL: {left}"


_ISSUED: set[int] = set()


def free_port():
    """A free loopback port not handed out before in this process: the kernel may give a just-closed
    port again, and two flags of one `ray start` on the same port fail it (CI saw
    ``--dashboard-agent-grpc-port`` and ``--ray-client-server-port`` both get 47109)."""
    for _ in range(100):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port not in _ISSUED:
            _ISSUED.add(port)
            return port
    raise RuntimeError("no free loopback port not already handed out after 100 tries")


def agent_ports():
    """Free ports for a node's agents: their defaults (e.g. the job agent's 52365) are taken by any
    other Ray on the machine (a training run's embedded one), and the job server then has no agent."""
    return [
        f"--dashboard-agent-listen-port={free_port()}",
        f"--dashboard-agent-grpc-port={free_port()}",
        f"--metrics-export-port={free_port()}",
        f"--runtime-env-agent-port={free_port()}",
    ]


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    home = tmp_path_factory.mktemp("rayhome")
    env = {
        **os.environ,
        "HOME": str(home),
        "RAY_USAGE_STATS_ENABLED": "0",
        "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}",
    }
    env.pop("RAY_ADDRESS", None)
    gcs, dash = free_port(), free_port()

    def ray(*args, check=True, **kw):
        return subprocess.run(
            [str(BIN / "ray"), *args], env=env, capture_output=True, text=True, check=check, timeout=180, **kw
        )

    # every node has its own temp dir, so that teardown stops these nodes only (_stop_nodes)
    head_tmp = tempfile.mkdtemp(prefix="rh", dir="/tmp")
    worker_tmp = tempfile.mkdtemp(prefix="rw", dir="/tmp")
    try:
        yield from _start_cluster(ray, env, gcs, dash, home, head_tmp, worker_tmp, agent_ports)
    finally:  # also when the setup fails: no nodes are left running
        _stop_nodes(head_tmp, worker_tmp)
        shutil.rmtree(head_tmp, ignore_errors=True)
        shutil.rmtree(worker_tmp, ignore_errors=True)


def _start_cluster(ray, env, gcs, dash, home, head_tmp, worker_tmp, agent_ports):
    ray("get-auth-token", "--generate")
    ray(
        "start",
        "--head",
        *agent_ports(),
        f"--ray-client-server-port={free_port()}",
        f"--port={gcs}",
        "--num-cpus=2",
        '--resources={"rollout": 1}',
        "--node-ip-address=127.0.0.1",
        "--dashboard-host=127.0.0.1",
        f"--dashboard-port={dash}",
        "--disable-usage-stats",
        f"--temp-dir={head_tmp}",
    )
    # The worker node gets its own (short: unix socket paths) temp dir, as a second machine would
    # have: nodes that share one also share runtime_resources/, and each node's runtime-env agent
    # re-extracts `--working-dir` packages there, deleting the copy a job on the other node runs in.
    ray(
        "start",
        f"--address=127.0.0.1:{gcs}",
        *agent_ports(),
        "--num-cpus=1",
        '--resources={"rollout": 1}',
        "--node-ip-address=127.0.0.1",
        f"--temp-dir={worker_tmp}",
    )
    deadline = time.time() + 120
    while time.time() < deadline and alive_nodes(env, gcs)[0] < 2:  # the worker registers asynchronously
        time.sleep(2)
    _wait_for_job_agent(ray, dash)
    yield {"env": env, "gcs": gcs, "dash": dash, "ray": ray, "home": home}


def _wait_for_job_agent(ray, dash, timeout_s=300.0):
    """Until the head's job agent takes a submission: the dashboard answers before its agent has
    registered, and a submission then fails with "No available agent to submit job, please try
    again later" (seen once in a clean-clone CI run; on a loaded 2-core machine the agent took over
    120 s to register)."""
    deadline = time.time() + timeout_s
    while True:
        proc = ray("job", "submit", "--address", f"http://127.0.0.1:{dash}", "--", "true", check=False)
        if proc.returncode == 0:
            return
        out = proc.stdout + proc.stderr
        if "No available agent" not in out or time.time() > deadline:
            raise AssertionError(f"the cluster's job server did not take a job:\n{out[-2000:]}")
        time.sleep(3)


def alive_nodes(env, gcs):
    """(alive nodes, total CPUs, total rollout) as the GCS sees them (``ray status`` lags)."""
    code = (
        f"import ray; ray.init(address='127.0.0.1:{gcs}', logging_level='ERROR')\n"
        "n = [x for x in ray.nodes() if x['Alive']]\n"
        "print(len(n), sum(x['Resources'].get('CPU', 0) for x in n), "
        "sum(x['Resources'].get('rollout', 0) for x in n))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    if proc.returncode != 0:
        return (0, 0.0, 0.0)
    n, cpu, rollout = proc.stdout.split()[-3:]
    return (int(n), float(cpu), float(rollout))


def _jobs_status(port, token=None):
    req = urllib.request.Request(f"http://127.0.0.1:{port}/api/jobs/")
    if token is not None:
        req.add_header("Authorization", f"Bearer {token}")
    try:
        with urllib.request.urlopen(req, timeout=30) as resp:
            return resp.status
    except urllib.error.HTTPError as exc:
        return exc.code


def test_two_nodes_are_up(cluster):
    assert alive_nodes(cluster["env"], cluster["gcs"]) == (2, 3.0, 2.0)


def test_submission_without_the_token_is_refused(cluster):
    token = (cluster["home"] / ".ray" / "auth_token").read_text().strip()
    assert _jobs_status(cluster["dash"]) == 401
    assert _jobs_status(cluster["dash"], "not-the-token") == 403
    assert _jobs_status(cluster["dash"], token) == 200
    wrong = cluster["home"] / "wrong_token"
    wrong.write_text("0" * 64)
    env = {**cluster["env"], "RAY_AUTH_TOKEN_PATH": str(wrong)}
    proc = subprocess.run(
        [
            str(BIN / "ray"),
            "job",
            "submit",
            "--address",
            f"http://127.0.0.1:{cluster['dash']}",
            "--",
            "echo",
            "hi",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0


def test_smoke_sweep_by_job_submit_runs_env_runners_on_both_nodes(cluster, tmp_path):
    out = tmp_path / "sweep"
    cmd = [
        str(BIN / "ray"),
        "job",
        "submit",
        "--address",
        f"http://127.0.0.1:{cluster['dash']}",
        "--working-dir",
        str(REPO),
        "--",
        "wmrmoe",
        "tune",
        "tune_configs/seeds.yaml",
        "--smoke",
        "--out",
        str(out),  # no --address: inside a Ray job the command uses the job's cluster
        "--no-progress",
        "--spec-set",
        "runners.num_env_runners=2",
        "--spec-set",
        "runners.rollout_resource=rollout",
        "--storage",  # both loopback nodes see this machine's disk: a shared filesystem
        str(tmp_path / "storage"),
    ]
    proc = subprocess.run(cmd, env=cluster["env"], capture_output=True, text=True, timeout=900, cwd=REPO)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
    assert "succeeded" in proc.stdout + proc.stderr
    meta = json.loads((out / "sweep.json").read_text())
    assert len(meta["runner_nodes"]) == 2, meta["runner_nodes"]
    assert (out / "results.parquet").exists()
    assert len(pq.read_table(out / "results.parquet")) >= 1
    assert len(pq.read_table(out / "episodes.parquet")) >= 1


def _trial_rows(exp_dir):
    rows = {}
    for trial in sorted(p for p in exp_dir.iterdir() if p.is_dir() and p.name.startswith("train_trial")):
        file = trial / "result.json"
        lines = file.read_text().splitlines() if file.exists() else []
        rows[trial.name] = [json.loads(x) for x in lines if x.strip()]
    return rows


def test_interrupted_sweep_resumes_without_rerunning_finished_trials(tmp_path):
    """Ctrl-C the driver while trial 2 runs; --resume keeps trial 1 and continues trial 2."""
    out = tmp_path / "sweep"
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    base = [
        sys.executable,
        "-m",
        "wmrmoe_ray.cli",
        "tune",
        "tune_configs/seeds.yaml",
        "--smoke",
        "--out",
        str(out),
        "--no-progress",
        "--workers",
        "1",
        "--spec-set",
        "max_concurrent_trials=1",
        "--spec-set",
        "budget.stop_env_steps=200",
        "--spec-set",
        "budget.checkpoint_every=2",
    ]
    proc = subprocess.Popen(
        base, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    exp = out / "tune" / "seeds"
    deadline = time.time() + 600
    interrupted = False
    while time.time() < deadline and proc.poll() is None:
        time.sleep(2)
        if not exp.exists():
            continue
        rows = _trial_rows(exp)
        done = [t for t, r in rows.items() if r and r[-1].get("env_steps", 0) >= 200]
        running = [
            t
            for t, r in rows.items()
            if r
            and 40 <= r[-1].get("env_steps", 0) < 200
            and any("checkpoint_dir_name" in x and x["checkpoint_dir_name"] for x in r)
        ]
        if done and running:
            proc.send_signal(signal.SIGINT)
            interrupted = True
            break
    assert interrupted, "the sweep never reached a finished trial plus a checkpointed running one"
    proc.communicate(timeout=300)
    before = _trial_rows(exp)
    finished = {t for t, r in before.items() if r and r[-1]["env_steps"] >= 200}
    unfinished = {t: r for t, r in before.items() if t not in finished and r}
    assert finished and unfinished
    resumed = subprocess.run(
        [*base, "--resume"], cwd=REPO, env=env, capture_output=True, text=True, timeout=900
    )
    assert resumed.returncode == 0, (resumed.stdout + resumed.stderr)[-4000:]
    after = _trial_rows(exp)
    for t in finished:  # not rerun: no new rows
        assert [r["env_steps"] for r in after[t]] == [r["env_steps"] for r in before[t]]
    for t, rows in unfinished.items():
        steps = [r["env_steps"] for r in after[t]]
        assert steps[-1] >= 200
        new = steps[len(rows) :]
        assert new and new[0] > 20, f"trial {t} restarted from scratch: {steps}"  # from its checkpoint
    assert (out / "results.parquet").exists()
