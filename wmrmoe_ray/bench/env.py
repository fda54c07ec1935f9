"""``wmrmoe bench env``: env steps/s of the ``stock`` and ``fast`` simulators, measured side by side.

For each density both simulators replay the same episodes (seeds ``--seed``, ``--seed + 1``, ...;
the same seeded ``wander`` actions: uniform acceleration, steering x0.1), so they do exactly the same
simulated work. Timing alternates stock and fast ``--repeats`` times and reports the median of
each; resets are inside the timed loop (as in sampling). Two clocks: wall time and this process'
CPU time (``time.process_time``), which is less disturbed by other processes on a shared machine;
the ratio is reported for both. A cProfile run of ``fast`` at the ``--profile-density`` then says
where the remaining time goes, grouped by stage and as the top functions.

``--identity N`` additionally replays N seeds x ``--identity-steps`` steps x every density x every
policy of :mod:`wmrmoe_ray.envs.fast.identity` on both simulators and compares everything bit for
bit; the exit code is 1 if anything differs.

Example::

    wmrmoe bench env                          # all three densities, text
    wmrmoe bench env --json                   # the same as JSON on stdout
    python -m wmrmoe_ray.bench.env --identity 20 --no-timing
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import platform
import pstats
import statistics
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from wmrmoe_ray.envs.config import DENSITY_LEVELS

# Stages of one env step in the profile summary: (label, file suffix, function name); cumulative
# times, so a stage includes what it calls.
_STAGES = (
    ("Road.act: IDM/MOBIL decisions", "envs/fast/road.py", "act"),
    ("  of which lane table build", "envs/fast/neighbours.py", "build"),
    ("Road.step: motion + lane update", "envs/fast/idm.py", "step"),
    ("Road.step: collisions (broad + stock narrow phase)", "envs/fast/road.py", "_collide_pairs"),
    ("  of which stock polygon test", "highway_env/utils.py", "are_polygons_intersecting"),
    ("scene snapshot", "envs/fast/scene.py", "scene_from_road"),
    ("observation", "envs/observation.py", "raw_observation"),
    ("observation normalise", "envs/observation.py", "normalise"),
    ("cost (risk field)", "envs/risk.py", "drf_cost"),
    ("ego action (highway-env ContinuousAction)", "highway_env/envs/common/action.py", "act"),
    ("reset (scene creation)", "envs/highway_cmdp.py", "reset"),
)


def _parse(argv: Sequence[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="wmrmoe bench env", description=__doc__.splitlines()[0])
    p.add_argument("--densities", default="low,medium,high", help="comma-separated density levels")
    p.add_argument("--steps", type=int, default=400, help="env steps per simulator per repeat")
    p.add_argument("--repeats", type=int, default=3, help="alternating stock/fast timing rounds")
    p.add_argument("--seed", type=int, default=0, help="first episode seed")
    p.add_argument("--profile-density", default="medium", help="density of the fast profile ('' = none)")
    p.add_argument("--profile-steps", type=int, default=400)
    p.add_argument("--top", type=int, default=15, help="functions listed in the profile")
    p.add_argument("--json", action="store_true", help="print one JSON document instead of text")
    p.add_argument("--no-timing", action="store_true", help="skip the timing (e.g. with --identity)")
    p.add_argument("--identity", type=int, default=0, metavar="N", help="also check identity on N seeds")
    p.add_argument("--identity-steps", type=int, default=200)
    p.add_argument("--identity-seed", type=int, default=10_000, help="first identity seed")
    args = p.parse_args(list(argv))
    args.densities = [d for d in args.densities.split(",") if d]
    for d in [*args.densities, *([args.profile_density] if args.profile_density else [])]:
        if d not in DENSITY_LEVELS:
            p.error(f"density {d!r} is unknown; use {', '.join(DENSITY_LEVELS)}")
    for name in ("steps", "repeats", "profile_steps", "identity_steps"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    if args.identity < 0:
        p.error("--identity must be >= 0")
    return args


def _run(env, steps: int, seed: int) -> None:
    """``steps`` env steps of ``wander`` actions, resetting with consecutive seeds when done.

    Raw ``env.step`` calls on purpose, not the harness's episode loop (``eval.episode.run_episode``):
    this times the simulator alone, without the per-step recording."""
    rng = np.random.default_rng(seed)
    scale = np.array([1.0, 0.1])
    env.reset(seed=seed)
    episode = 0
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(rng.uniform(-1.0, 1.0, size=2) * scale)
        if terminated or truncated:
            episode += 1
            env.reset(seed=seed + episode)


def _time(env, steps: int, seed: int) -> tuple[float, float]:
    """(wall s, CPU s) of :func:`_run`."""
    w0, c0 = time.perf_counter(), time.process_time()
    _run(env, steps, seed)
    return time.perf_counter() - w0, time.process_time() - c0


def measure(density: str, steps: int, repeats: int, seed: int) -> dict[str, Any]:
    """Median steps/s of both simulators at one density, timed alternately in this process."""
    from wmrmoe_ray.envs.highway_cmdp import HighwayCMDPEnv

    envs = {sim: HighwayCMDPEnv(density=density, simulator=sim) for sim in ("stock", "fast")}
    for env in envs.values():  # warm-up: imports, caches
        _run(env, 20, seed)
    times: dict[str, dict[str, list[float]]] = {s: {"wall": [], "cpu": []} for s in envs}
    for _ in range(repeats):
        for sim, env in envs.items():
            wall, cpu = _time(env, steps, seed)
            times[sim]["wall"].append(wall)
            times[sim]["cpu"].append(cpu)
    out: dict[str, Any] = {"steps": steps, "repeats": repeats}
    for clock in ("wall", "cpu"):
        rate = {s: steps / statistics.median(times[s][clock]) for s in envs}
        out[clock] = {"stock": rate["stock"], "fast": rate["fast"], "ratio": rate["fast"] / rate["stock"]}
    return out


def profile(density: str, steps: int, seed: int, top: int) -> dict[str, Any]:
    """cProfile of the fast simulator: time per stage and the top functions by own time."""
    from wmrmoe_ray.envs.highway_cmdp import HighwayCMDPEnv

    env = HighwayCMDPEnv(density=density, simulator="fast")
    _run(env, 20, seed)
    prof = cProfile.Profile()
    prof.enable()
    _run(env, steps, seed)
    prof.disable()
    stats = pstats.Stats(prof)
    total = max(getattr(stats, "total_tt", 0.0), 1e-12)
    entries = stats.stats  # type: ignore[attr-defined]
    stages = []
    for label, suffix, name in _STAGES:
        cum = sum(v[3] for (f, _, fn), v in entries.items() if fn == name and f.endswith(suffix))
        stages.append({"stage": label, "seconds": cum, "share": cum / total})
    buf = io.StringIO()
    pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(top)
    lines = [ln for ln in buf.getvalue().splitlines() if ln.strip()]
    start = next((i for i, ln in enumerate(lines) if ln.lstrip().startswith("ncalls")), 0)
    return {
        "density": density,
        "steps": steps,
        "profiled_seconds": total,
        "ms_per_step_profiled": 1000 * total / steps,
        "stages": stages,
        "top_by_own_time": lines[start : start + top + 1],
    }


def identity(seeds: int, steps: int, first_seed: int, densities: Sequence[str]) -> dict[str, Any]:
    """Bit-identity of fast vs stock over ``seeds`` x ``densities`` x every policy."""
    from wmrmoe_ray.envs.fast.identity import POLICIES, compare_episode

    rows, t0 = [], time.perf_counter()
    for density in densities:
        for policy in POLICIES:
            group = [
                compare_episode(density, s, policy, steps=steps)
                for s in range(first_seed, first_seed + seeds)
            ]
            rows += group
            same, elapsed = sum(r.identical for r in group), time.perf_counter() - t0
            print(f"identity {density} {policy}: {same}/{seeds} identical ({elapsed:.0f} s)", file=sys.stderr)
    failed = [r for r in rows if not r.identical]
    return {
        "episodes": len(rows),
        "steps_compared": sum(r.steps for r in rows),
        "densities": list(densities),
        "policies": list(POLICIES),
        "seeds": [first_seed, first_seed + seeds - 1],
        "steps_per_episode": steps,
        "ended_early": sum(r.terminated_at is not None and r.terminated_at < steps - 1 for r in rows),
        "identical": len(rows) - len(failed),
        "max_abs_diff": max((r.max_abs_diff for r in rows), default=0.0),
        "failures": [
            {"density": r.density, "seed": r.seed, "policy": r.policy, "mismatches": r.mismatches[:3]}
            for r in failed
        ],
        "wall_s": time.perf_counter() - t0,
    }


def _print_text(result: dict[str, Any]) -> None:
    print(f"wmrmoe bench env  ({result['machine']})")
    if result.get("timing"):
        print(f"{'density':8} {'clock':5} {'stock steps/s':>14} {'fast steps/s':>13} {'ratio':>7}")
        for density, m in result["timing"].items():
            for clock in ("wall", "cpu"):
                c = m[clock]
                print(f"{density:8} {clock:5} {c['stock']:14.1f} {c['fast']:13.1f} {c['ratio']:7.2f}")
    prof = result.get("profile")
    if prof:
        print(
            f"\nwhere fast's time goes ({prof['density']}, {prof['steps']} steps under cProfile, "
            f"{prof['ms_per_step_profiled']:.2f} ms/step profiled):"
        )
        for s in prof["stages"]:
            print(f"  {s['stage']:52} {100 * s['share']:5.1f} %")
        print("\n".join(["", "top functions by own time:", *prof["top_by_own_time"]]))
    ident = result.get("identity")
    if ident:
        print(
            f"\nidentity: {ident['identical']}/{ident['episodes']} episodes bit-identical "
            f"({ident['steps_compared']} steps; seeds {ident['seeds'][0]}..{ident['seeds'][1]} x "
            f"{','.join(ident['densities'])} x {','.join(ident['policies'])}; "
            f"max |diff| {ident['max_abs_diff']:g}; {ident['wall_s']:.0f} s)"
        )
        for f in ident["failures"]:
            print(f"  DIFFERS {f['density']} seed {f['seed']} {f['policy']}: {f['mismatches']}")


def _cpus() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def main(argv: Sequence[str]) -> int:
    args = _parse(argv)
    result: dict[str, Any] = {
        "machine": f"{platform.machine()}, {_cpus()} CPUs, python {platform.python_version()}",
        "command": "wmrmoe bench env " + " ".join(argv),
    }
    if not args.no_timing:
        result["timing"] = {d: measure(d, args.steps, args.repeats, args.seed) for d in args.densities}
        if args.profile_density:
            result["profile"] = profile(args.profile_density, args.profile_steps, args.seed, args.top)
    if args.identity:
        result["identity"] = identity(args.identity, args.identity_steps, args.identity_seed, args.densities)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        _print_text(result)
    return 1 if result.get("identity", {}).get("failures") else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
