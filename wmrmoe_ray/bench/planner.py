"""``wmrmoe bench planner``: latency of one GMM-CCEM decision and its achieved FLOP/s.

Builds every part of the method from a preset with random weights (the RSSM, the long-term
expert's actor, the router, the rule expert), warm-starts the planner with one decision, then
times ``--repeats`` steady-state decisions (each from the previous decision's memory) on
``--threads`` CPU threads or one CUDA device. Latency does not depend on the weights' values.

FLOPs: ``torch.utils.flop_counter.FlopCounterMode`` over one decision, which counts the matrix
products (linear layers, GRU gates, einsum/bmm); elementwise work (LayerNorm, softmax, the rule
expert, EM's distance terms) is not counted, so ``achieved_gflops`` is a lower bound on the work
done. ``matmul_peak_gflops`` is a plain square fp32 ``torch.matmul`` timed in the same process on
the same threads or device, the reference for ``fraction_of_peak``. FLOPs are those executed: the
packed kernels (``planner.kernel``, docs/PLANNER.md "Kernels") gather the one-hot latent's
products instead of multiplying them, so they count fewer than the reference kernel.

Alternating with the decisions (so that a change in the machine's speed hits both alike) it times
the **floor**, the same kernel's ``I`` passes of ``H`` imagination steps over ``B x N`` rows with
nothing else, and prints ``planner_over_floor``; ``--reference`` (or ``--against KERNEL``) also times that
kernel's decisions the same way and prints ``speedup_vs_reference`` (``speedup_vs_KERNEL``).

Example::

    wmrmoe bench planner --preset cpu --json
    wmrmoe bench planner --preset cpu --batch 8 --json
    wmrmoe bench planner --preset cpu --kernel compiled --reference --json
    wmrmoe bench planner --preset paper --repeats 5 --json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from wmrmoe_ray.cli.common import UsageError, add_assignments, parse_assignments
from wmrmoe_ray.core.config import PRESETS, MethodConfig, build_parts
from wmrmoe_ray.core.imagination import kernel_for
from wmrmoe_ray.core.layout import DEFAULT_LAYOUT, FEATURES_PER_VEHICLE
from wmrmoe_ray.core.planner import PlannerConfig, PlanResult, plan
from wmrmoe_ray.core.protocols import expand_state
from wmrmoe_ray.core.strict_config import ConfigError, deep_merge


def scene(batch: int) -> torch.Tensor:
    """A plausible normalised observation (B, D): ego in lane 1 at 25 m/s, three neighbours."""
    raw = np.zeros(DEFAULT_LAYOUT.obs_dim)
    raw[:6] = (100.0, 4.0, 25.0, 0.0, 1.0, 0.0)
    for i, (dx, dy, dvx) in enumerate([(20.0, 0.0, -5.0), (-15.0, 4.0, 2.0), (35.0, -4.0, -3.0)]):
        j = FEATURES_PER_VEHICLE * (1 + i)
        raw[j : j + 6] = (dx, dy, dvx, 0.0, 1.0, 0.0)
    off, scale = DEFAULT_LAYOUT.offsets_scales()
    norm = (raw - off) / scale
    norm[FEATURES_PER_VEHICLE * 4 :] = 0.0
    return torch.tensor(norm, dtype=torch.float32).expand(batch, -1).clone()


def matmul_peak_gflops(device: torch.device, n: int = 1024, reps: int = 20) -> float:
    """Best-of-``reps`` GFLOP/s of an ``n x n`` fp32 matmul (2 n^3 FLOPs) on ``device``."""
    a = torch.randn(n, n, device=device)
    b = torch.randn(n, n, device=device)
    best = float("inf")
    for _ in range(3):
        a @ b
    for _ in range(reps):
        _sync(device)
        t0 = time.perf_counter()
        a @ b
        _sync(device)
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best / 1e9


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _setup(cfg: MethodConfig, batch: int, device: torch.device, seed: int) -> tuple[Any, ...]:
    torch.manual_seed(seed)
    parts = build_parts(cfg, device)
    wm = parts.world_model
    for m in (wm, parts.expert, parts.router):
        m.eval()
    obs = scene(batch).to(device)
    gen = torch.Generator(device=device).manual_seed(seed)
    with torch.no_grad():
        state, _ = wm.obs_step(
            wm.initial_state(batch),
            torch.zeros(batch, cfg.planner.action_dim, device=device),
            obs,
            torch.ones(batch, dtype=torch.bool, device=device),
            generator=gen,
        )
    return parts, obs, state, gen


@torch.no_grad()
def imagine_floor(wm: Any, state: dict[str, torch.Tensor], pc: PlannerConfig, gen: torch.Generator) -> None:
    """The floor: ``I`` passes of ``H`` imagination steps (transition and heads) over ``B x N`` rows.

    The same kernel as the planner's (``pc.kernel``), under actions drawn beforehand; no experts,
    no EM, no selection, no accumulation of returns.
    """
    B = state["deter"].shape[0]
    R = B * pc.candidates
    actions = torch.rand(pc.horizon, R, pc.action_dim, generator=gen, device=gen.device) * 2.0 - 1.0
    actions = actions.to(state["deter"].device)
    kernel = kernel_for(wm, pc.kernel)
    for _ in range(pc.iterations):
        if kernel is not None:
            deter, _, z_in = kernel.start(state, pc.candidates)
            for k in range(pc.horizon):
                out = kernel.step(deter, z_in, actions[k], gen, pc.imagine_sample)
                deter, z_in = out.deter, out.z_in
        else:
            s = expand_state(state, pc.candidates)
            for k in range(pc.horizon):
                s = wm.img_step(s, actions[k], generator=gen, sample=pc.imagine_sample)
                wm.predict(wm.features(s))


def run(
    cfg: MethodConfig,
    batch: int,
    device: torch.device,
    repeats: int,
    warmup: int,
    seed: int = 0,
    against: str | None = None,
) -> dict[str, Any]:
    """Time ``repeats`` decisions and, alternating with them, the floor (and kernel ``against``'s
    decisions, e.g. ``"reference"``); returns the benchmark record (without the matmul peak)."""
    parts, obs, state, gen = _setup(cfg, batch, device, seed)
    kwargs = dict(
        generator=gen, actor=parts.expert.actor, rule=parts.rule, router=parts.router, lagrange_lambda=0.1
    )
    ref_cfg = dataclasses.replace(cfg.planner, kernel=against or cfg.planner.kernel)

    def decide(memory: Any, pc: PlannerConfig = cfg.planner) -> PlanResult:
        return plan(parts.world_model, state, obs, pc, memory=memory, **kwargs)  # type: ignore[arg-type]

    def timed(fn: Any) -> float:
        _sync(device)
        t0 = time.perf_counter()
        fn()
        _sync(device)
        return time.perf_counter() - t0

    result = decide(None)
    ref_result = result
    for _ in range(warmup):
        result = decide(result.memory)
        imagine_floor(parts.world_model, state, cfg.planner, gen)
        if against:
            ref_result = decide(ref_result.memory, ref_cfg)
    with FlopCounterMode(display=False) as counter:
        decide(result.memory)
    flops = counter.get_total_flops()
    with FlopCounterMode(display=False) as counter:
        imagine_floor(parts.world_model, state, cfg.planner, gen)
    floor_flops = counter.get_total_flops()
    times, floor_times, ref_times = [], [], []
    box: list[PlanResult] = [result, ref_result]
    for _ in range(repeats):  # alternating, so that a change in the machine's speed hits all alike
        times.append(timed(lambda: box.__setitem__(0, decide(box[0].memory))))
        floor_times.append(timed(lambda: imagine_floor(parts.world_model, state, cfg.planner, gen)))
        if against:
            ref_times.append(timed(lambda: box.__setitem__(1, decide(box[1].memory, ref_cfg))))
    median = statistics.median(times)
    floor = statistics.median(floor_times)
    p95 = float(np.percentile(times, 95))
    record = {
        "median_ms": round(median * 1e3, 3),
        "p95_ms": round(p95 * 1e3, 3),
        "per_decision_ms": round(median * 1e3 / batch, 3),
        "floor_ms": round(floor * 1e3, 3),
        "planner_over_floor": round(median / floor, 3),
        "batch": batch,
        "kernel": cfg.planner.kernel,
        "gflop_per_decision": round(flops / 1e9, 4),
        "achieved_gflops": round(flops / 1e9 / median, 3),
        "floor_gflop": round(floor_flops / 1e9, 4),
        "floor_gflops": round(floor_flops / 1e9 / floor, 3),
        "repeats": repeats,
        "candidates": cfg.planner.candidates,
        "horizon": cfg.planner.horizon,
        "iterations": cfg.planner.iterations,
        "components": cfg.planner.components,
        "elites": cfg.planner.elites,
        "execute": cfg.planner.execute,
        "feat_dim": parts.world_model.feat_dim,
    }
    if against:
        ref_median = statistics.median(ref_times)
        record |= {
            f"{against}_median_ms": round(ref_median * 1e3, 3),
            f"speedup_vs_{against}": round(ref_median / median, 3),
        }
    return record


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="wmrmoe bench planner", description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="cpu", choices=sorted(PRESETS), help="method preset (default: cpu)")
    p.add_argument("--batch", type=int, default=1, help="environments planned together, B (default: 1)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default: 1)")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="device (default: cpu)")
    p.add_argument("--repeats", type=int, default=None, help="timed decisions (default: 50; paper: 5)")
    p.add_argument("--warmup", type=int, default=3, help="untimed decisions first (default: 3)")
    p.add_argument(
        "--kernel",
        choices=["fused", "native", "compiled", "reference"],
        default=None,
        help="imagination kernel (planner.kernel; default: the preset's)",
    )
    p.add_argument(
        "--reference",
        action="store_true",
        help="also time the reference kernel's decisions, alternating, and print the speedup",
    )
    p.add_argument(
        "--against",
        choices=["fused", "native", "compiled", "reference"],
        default=None,
        help="also time this kernel's decisions, alternating, and print the speedup (--reference: reference)",
    )
    add_assignments(
        p,
        "--method-set",
        dest="overrides",
        help="method override, e.g. --method-set planner.candidates=128 (repeatable)",
        what="method overrides KEY=VALUE",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--"]:  # `wmrmoe bench planner -- --preset cpu`: the CLI passes the separator on
        argv = argv[1:]
    args = build_parser().parse_args(argv)
    try:
        if args.batch < 1 or args.threads < 1:
            raise ConfigError("--batch and --threads must be >= 1.")
        overrides = parse_assignments(args.overrides, "--method-set", "planner.candidates=128")
        if args.kernel is not None:
            overrides = deep_merge(overrides, {"planner": {"kernel": args.kernel}})
        cfg = MethodConfig.from_preset(args.preset, overrides)
    except (ConfigError, UsageError) as exc:
        print(f"wmrmoe bench planner: error: {exc}", file=sys.stderr)
        return 2
    if args.device == "cuda" and not torch.cuda.is_available():
        print("wmrmoe bench planner: error: --device cuda but no CUDA device is visible.", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    repeats = args.repeats if args.repeats is not None else (5 if args.preset == "paper" else 50)
    record = run(
        cfg,
        args.batch,
        device,
        max(1, repeats),
        max(0, args.warmup),
        against=args.against or ("reference" if args.reference else None),
    )
    peak = matmul_peak_gflops(device, n=4096 if device.type == "cuda" else 1024)
    record |= {
        "threads": args.threads,
        "matmul_peak_gflops": round(peak, 2),
        "fraction_of_peak": round(record["achieved_gflops"] / peak, 5),
        "floor_fraction_of_peak": round(record["floor_gflops"] / peak, 5),
        "preset": args.preset,
        "device": str(device) if device.type == "cpu" else torch.cuda.get_device_name(device),
        "torch": torch.__version__,
    }
    if args.json:
        print(json.dumps(record))
    else:
        for k, v in record.items():
            print(f"{k:>20}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
