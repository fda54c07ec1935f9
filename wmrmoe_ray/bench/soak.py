"""Memory soak of a long training run: resident memory of the driver and of every env runner.

``wmrmoe bench soak [--minutes 60] [--interval-s 60] --out DIR [-- TRAIN ARGS...]`` starts
``wmrmoe train`` (by default the README's main command: ``cpu`` preset, 2 env runners x 4 envs,
an env-step limit it does not reach) as a child process with ``--out DIR/train``, and every
``--interval-s`` seconds reads the resident set size (``VmRSS`` in ``/proc``, Linux only) of

- the driver (the ``wmrmoe train`` process, which also runs the learner and holds the replay), and
- each env runner process, found by the process ids that training writes to ``placement.json``
  (a runner restarted by Ray is a new process: the old id is sampled until it is gone).

After ``--minutes`` it stops training with SIGTERM (checkpoint and results are saved; continue
with ``wmrmoe train ... --out DIR/train --resume``) and writes ``DIR/soak.jsonl`` (one line per
sample) and ``DIR/soak.json``: per process, the RSS at the first sample after ``--warmup-min``
(10 by default) and at the last sample, the growth between them in percent, and ``passed`` when
every process grew less than ``--max-growth-pct`` (5 by default). The replay buffer grows by design
(one stored env step per env step, its pages touched as they are written); its megabytes
(``replay_steps`` x ``replay_bytes_per_step`` of the results rows) are reported beside the
driver's growth, and the driver's growth less the replay's too.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

MAIN_COMMAND = [
    "--preset", "cpu", "--stop-env-steps", "10000000", "--num-env-runners", "2",
    "--num-envs-per-runner", "4",
]  # fmt: skip


def rss_mb(pid: int) -> float | None:
    """Resident set size of process ``pid`` in MiB, or None if it is gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return None
    return None


def runner_pids(train_out: Path) -> dict[str, int]:
    """``{"runner<index>": pid}`` from the latest entry of ``placement.json`` (empty before it)."""
    path = train_out / "placement.json"
    try:
        entries = json.loads(path.read_text())
    except (FileNotFoundError, ValueError):
        return {}
    if not entries:
        return {}
    return {f"runner{r['worker_index']}": int(r["pid"]) for r in entries[-1]["env_runners"]}


def _slope(t: list[float], v: list[float]) -> float:
    """Least-squares slope of ``v`` against ``t`` (per second)."""
    n = len(t)
    mt, mv = sum(t) / n, sum(v) / n
    den = sum((x - mt) ** 2 for x in t)
    return sum((x - mt) * (y - mv) for x, y in zip(t, v, strict=True)) / den if den > 0 else 0.0


def growth(samples: list[dict[str, Any]], warmup_s: float) -> dict[str, dict[str, float]]:
    """Per process name: RSS at the first sample at or after ``warmup_s`` and at its last sample,
    and the growth between them in percent (pure; samples as written to ``soak.jsonl``)."""
    out: dict[str, dict[str, float]] = {}
    names = sorted({n for s in samples for n in s["rss_mb"]})
    for name in names:
        series = [(s["t_s"], s["rss_mb"][name]) for s in samples if s["rss_mb"].get(name) is not None]
        after = [(t, v) for t, v in series if t >= warmup_s]
        if len(after) < 2:
            continue
        (t0, v0), (t1, v1) = after[0], after[-1]
        out[name] = {
            "t_start_s": t0,
            "t_end_s": t1,
            "rss_start_mb": round(v0, 1),
            "rss_end_mb": round(v1, 1),
            "rss_max_mb": round(max(v for _, v in after), 1),
            "growth_pct": round(100.0 * (v1 - v0) / v0, 2),
            "slope_mb_per_h": round(_slope([t for t, _ in after], [v for _, v in after]) * 3600.0, 2),
        }
    return out


def _replay_mb(train_out: Path) -> dict[float, float]:
    """Replay megabytes by wall second of the run, from its results rows (empty if unreadable)."""
    try:
        import pyarrow.parquet as pq

        cols = ["wall_s", "replay_steps", "replay_bytes_per_step"]
        t = pq.read_table(train_out / "results.parquet", columns=cols).to_pydict()
    except Exception:  # an absent column or a file being rewritten: report without it
        return {}
    return {
        w: n * b / 2**20
        for w, n, b in zip(t["wall_s"], t["replay_steps"], t["replay_bytes_per_step"], strict=True)
    }


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    train_extra: list[str] = []
    if "--" in argv:
        i = argv.index("--")
        argv, train_extra = argv[:i], argv[i + 1 :]
    p = argparse.ArgumentParser(prog="wmrmoe bench soak", description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=60.0, help="training time before SIGTERM (default 60)")
    p.add_argument("--interval-s", type=float, default=60.0, help="seconds between samples (default 60)")
    p.add_argument(
        "--warmup-min", type=float, default=10.0, help="growth is measured after this (default 10)"
    )
    p.add_argument("--max-growth-pct", type=float, default=5.0, help="pass if every process grew less")
    p.add_argument("--out", required=True, help="output directory (training goes to OUT/train)")
    p.add_argument("--analyse", action="store_true", help="only recompute soak.json from OUT/soak.jsonl")
    args = p.parse_args(argv)
    if args.analyse:
        path = Path(args.out) / "soak.jsonl"
        if not path.exists():
            p.error(f"--analyse: {path} does not exist")
        samples = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
        before = (
            json.loads((Path(args.out) / "soak.json").read_text())
            if (Path(args.out) / "soak.json").exists()
            else {}
        )
        return report(
            Path(args.out), samples, args.warmup_min, args.max_growth_pct, before.get("command", []),
            before.get("train_exit_code"), None, before.get("minutes", args.minutes),
        )  # fmt: skip
    if sys.platform != "linux":
        p.error("the soak reads /proc and runs on Linux only")
    if args.minutes <= args.warmup_min:
        p.error(f"--minutes {args.minutes} must exceed --warmup-min {args.warmup_min}")
    if args.interval_s <= 0:
        p.error("--interval-s must be positive")
    out = Path(args.out)
    train_out = out / "train"
    if "--out" in train_extra:
        p.error("the training output is OUT/train; do not pass --out after --")
    if train_out.exists() and "--resume" not in train_extra:
        p.error(f"{train_out} exists: choose a new --out, or pass '-- ... --resume' to continue it")
    out.mkdir(parents=True, exist_ok=True)
    cmd = [
        sys.executable,
        "-m",
        "wmrmoe_ray",
        "train",
        *(train_extra or MAIN_COMMAND),
        "--out",
        str(train_out),
    ]
    if train_extra and "--stop-env-steps" not in train_extra:
        cmd += ["--stop-env-steps", "10000000"]
    print("soak: " + " ".join(cmd), flush=True)
    log = open(out / "train.log", "ab")  # noqa: SIM115 - open for the child's lifetime
    child = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
    samples: list[dict[str, Any]] = []
    seen: dict[str, int] = {}
    t0 = time.monotonic()
    deadline = t0 + 60.0 * args.minutes
    stopped_early = None
    interrupted: list[int] = []  # SIGTERM / SIGINT of the soak: stop training too, then report

    def _on_signal(signum: int, _frame: Any) -> None:
        interrupted.append(signum)

    previous = {s: signal.signal(s, _on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    with open(out / "soak.jsonl", "a") as jl:
        while True:
            now = time.monotonic()
            if child.poll() is not None:
                stopped_early = child.returncode
                break
            for name, pid in runner_pids(train_out).items():
                seen[name] = pid
            rss = {"driver": rss_mb(child.pid), **{n: rss_mb(pid) for n, pid in seen.items()}}
            sample = {"t_s": round(now - t0, 1), "rss_mb": rss, "pids": {"driver": child.pid, **seen}}
            samples.append(sample)
            jl.write(json.dumps(sample) + "\n")
            jl.flush()
            shown = ", ".join(f"{n} {v:.0f}" for n, v in rss.items() if v is not None)
            print(f"soak {sample['t_s'] / 60:5.1f} min: RSS MiB {shown}", flush=True)
            if now >= deadline or interrupted:
                break
            wake = time.monotonic() + max(0.0, min(args.interval_s, deadline - time.monotonic()))
            while not interrupted and time.monotonic() < wake and child.poll() is None:
                time.sleep(min(1.0, max(0.0, wake - time.monotonic())))
            if interrupted:
                print(f"soak: signal {interrupted[0]}, stopping training (checkpoint saved)", flush=True)
                break
    if stopped_early is None:
        child.send_signal(signal.SIGTERM)
        try:
            rc = child.wait(timeout=600)
        except subprocess.TimeoutExpired:
            child.kill()
            rc = child.wait()
    else:
        rc = stopped_early
    for s, handler in previous.items():
        signal.signal(s, handler)
    log.close()
    return report(out, samples, args.warmup_min, args.max_growth_pct, cmd, rc, stopped_early, args.minutes)


def _planner_start_s(train_out: Path) -> float | None:
    """The run's wall second when the planner first acted (``planned_frac > 0``), or None."""
    try:
        import pyarrow.parquet as pq

        t = pq.read_table(train_out / "results.parquet", columns=["wall_s", "planned_frac"]).to_pydict()
    except Exception:  # not there yet, or an older file without the column
        return None
    return next((w for w, f in zip(t["wall_s"], t["planned_frac"], strict=True) if f and f > 0), None)


def report(
    out: Path,
    samples: list[dict[str, Any]],
    warmup_min: float,
    max_growth_pct: float,
    cmd: list[str],
    rc: int | None,
    stopped_early: int | None,
    minutes: float,
) -> int:
    """Write ``soak.json`` from the samples and print the figures; 0 when every process grew less
    than ``max_growth_pct`` after the warmup."""
    result = growth(samples, 60.0 * warmup_min)
    train_out = out / "train"
    replay = _replay_mb(train_out)
    planner_s = _planner_start_s(train_out)
    summary: dict[str, Any] = {
        "command": cmd,
        "minutes": minutes,
        "warmup_min": warmup_min,
        "max_growth_pct": max_growth_pct,
        "train_exit_code": rc,
        "stopped_early": stopped_early is not None,
        "samples": len(samples),
        "processes": result,
        "planner_start_s": planner_s,
        "cpu_count": os.cpu_count(),
    }
    if planner_s is not None:  # the same figure from the planner's start on (runners allocate then)
        summary["processes_after_planner_start"] = growth(samples, planner_s + 60.0 * warmup_min)
    if replay and "driver" in result:
        walls = sorted(replay)
        d = result["driver"]
        r0 = min(walls, key=lambda w: abs(w - d["t_start_s"]))
        r1 = walls[-1]
        grown = replay[r1] - replay[r0]
        summary["replay_mb"] = {"start": round(replay[r0], 1), "end": round(replay[r1], 1)}
        summary["driver_growth_less_replay_pct"] = round(
            100.0 * (d["rss_end_mb"] - d["rss_start_mb"] - grown) / d["rss_start_mb"], 2
        )
    summary["passed"] = (
        bool(result)
        and stopped_early is None
        and all(r["growth_pct"] < max_growth_pct for r in result.values())
    )
    (out / "soak.json").write_text(json.dumps(summary, indent=2) + "\n")
    for label, figures in (
        ("", result),
        (" (after the planner's start)", summary.get("processes_after_planner_start", {})),
    ):
        for name, r in figures.items():
            print(
                f"{name}{label}: {r['rss_start_mb']:.0f} MiB at {r['t_start_s'] / 60:.1f} min -> "
                f"{r['rss_end_mb']:.0f} MiB at {r['t_end_s'] / 60:.1f} min "
                f"({r['growth_pct']:+.2f} %, max {r['rss_max_mb']:.0f}, "
                f"slope {r['slope_mb_per_h']:+.1f} MiB/h)"
            )
    if "driver_growth_less_replay_pct" in summary:
        print(f"driver growth less the replay's: {summary['driver_growth_less_replay_pct']:+.2f} %")
    if stopped_early is not None:
        print(
            f"soak: training ended by itself (exit {stopped_early}) before {minutes} min; see {out}/train.log"
        )
        return 1
    verdict = "passed" if summary["passed"] else "FAILED"
    print(f"soak {verdict} (every process under {max_growth_pct} % after {warmup_min} min); {out}/soak.json")
    return 0 if summary["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
