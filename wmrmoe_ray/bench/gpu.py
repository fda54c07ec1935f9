"""``python -m wmrmoe_ray.bench.gpu``: the GPU figures in one prepared run.

Measures, on one device, what the CPU benchmarks measure here:

- the planner (``wmrmoe bench planner``) of a preset (default ``paper``) at B = 1 and B = 64 (one
  env runner's envs planned in one call), with the fused kernel and with the compiled one
  (``planner.kernel``), each beside its floor (the imagination steps alone) and the device's own
  matmul peak;
- the learner's updates/s (``python -m wmrmoe_ray.bench.train --mode learner``) on the device.

Every figure is written to ``--out`` (JSON) as soon as it is measured, so a run cut short by its
time limit keeps what it measured. ``--device cpu --preset debug --quick`` runs the same script
here in seconds (the test of this script). No GPU figure of this project was measured until this
script ran on one; docs/PLANNER.md "GPU" says how to run it.

Example (on a machine with a CUDA device and this package installed)::

    python -m wmrmoe_ray.bench.gpu --device cuda --out gpu.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import torch


def _write(out: Path, record: dict[str, Any]) -> None:
    tmp = out.with_suffix(out.suffix + ".tmp")
    tmp.write_text(json.dumps(record, indent=2))
    os.replace(tmp, out)


def planner_figures(preset: str, device: str, batch: int, kernel: str, repeats: int) -> dict[str, Any]:
    from wmrmoe_ray.bench import planner as bench
    from wmrmoe_ray.core.config import MethodConfig

    cfg = MethodConfig.from_preset(preset, {"planner": {"kernel": kernel}})
    dev = torch.device(device)
    record = bench.run(cfg, batch, dev, repeats, warmup=2)
    peak = bench.matmul_peak_gflops(dev, n=4096 if dev.type == "cuda" else 512)
    record |= {
        "matmul_peak_gflops": round(peak, 2),
        "fraction_of_peak": round(record["achieved_gflops"] / peak, 5),
    }
    return record


def learner_figures(preset: str, device: str, seconds: float) -> dict[str, Any]:
    cmd = [
        sys.executable,
        "-m",
        "wmrmoe_ray.bench.train",
        "--mode",
        "learner",
        "--preset",
        preset,
        "--device",
        device,
        "--seconds",
        str(seconds),
        "--json",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        return {"error": f"exit {proc.returncode}", "stderr_tail": proc.stderr[-2000:]}
    text = proc.stdout
    return dict(json.loads(text[text.index("{") :])["learner"])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m wmrmoe_ray.bench.gpu", description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda", choices=["cuda", "cpu"], help="device (default: cuda)")
    p.add_argument("--preset", default="paper", help="method preset (default: paper)")
    p.add_argument("--batches", default="1,64", help="planner batch sizes B (default: 1,64)")
    p.add_argument("--kernels", default="fused,compiled", help="planner kernels (default: fused,compiled)")
    p.add_argument("--repeats", type=int, default=10, help="timed decisions per figure (default: 10)")
    p.add_argument("--learner-seconds", type=float, default=60.0, help="learner figure time (default: 60)")
    p.add_argument(
        "--quick", action="store_true", help="2 repeats, B = 1 and 2, 3 s of learner (a smoke run)"
    )
    p.add_argument(
        "--out", type=Path, default=Path("gpu_bench.json"), help="JSON record (default: gpu_bench.json)"
    )
    args = p.parse_args(argv)
    if args.device == "cuda" and not torch.cuda.is_available():
        print(
            "bench.gpu: error: --device cuda but no CUDA device is visible; use --device cpu.",
            file=sys.stderr,
        )
        return 2
    try:
        batches = [int(b) for b in args.batches.split(",")]
        kernels = args.kernels.split(",")
    except ValueError:
        batches, kernels = [], []
    if not batches or min(batches) < 1 or not set(kernels) <= {"fused", "compiled", "reference"}:
        p.error(
            f"--batches {args.batches!r} / --kernels {args.kernels!r}: e.g. --batches 1,64 --kernels fused"
        )
    repeats, learner_s = args.repeats, args.learner_seconds
    if args.quick:
        batches, repeats, learner_s = [1, 2], 2, 3.0
    if args.out.parent and not args.out.parent.exists():
        p.error(f"--out {args.out}: folder {args.out.parent} does not exist")
    from wmrmoe_ray.core.config import PRESETS

    if args.preset not in PRESETS:
        p.error(f"--preset {args.preset!r}: choose one of {', '.join(PRESETS)}")
    name = torch.cuda.get_device_name() if args.device == "cuda" else "cpu"
    record: dict[str, Any] = {
        "device": name,
        "torch": torch.__version__,
        "preset": args.preset,
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "planner": [],
        "learner": None,
    }
    _write(args.out, record)
    for kernel in kernels:
        for batch in batches:
            figure = planner_figures(args.preset, args.device, batch, kernel, repeats)
            record["planner"].append(figure)
            _write(args.out, record)
            print(
                f"planner {kernel} B={batch}: {figure['median_ms']:.1f} ms per call "
                f"({figure['per_decision_ms']:.2f} ms per decision), floor {figure['floor_ms']:.1f} ms, "
                f"{figure['fraction_of_peak']:.1%} of the matmul peak",
                flush=True,
            )
    record["learner"] = learner_figures(args.preset, args.device, learner_s)
    _write(args.out, record)
    print(f"learner: {record['learner']}", flush=True)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
