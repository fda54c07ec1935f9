"""``wmrmoe train``: WM-RMoE on RLlib, locally or on a Ray cluster, with checkpoints and resume.

Writes under ``--out``:
- ``config.json``: the resolved method config, env config and runner settings;
- ``results.parquet``: one row per training iteration (env steps, steps/s, SR, AER, AEC, lambda,
  router weights, losses, timings), appended across ``--resume``; its schema, with each column's
  unit and meaning, is :mod:`wmrmoe_ray.rllib.results`;
- ``checkpoint/``: the latest checkpoint (RLlib state + ``wmrmoe_policy.pt``), replaced atomically.
- ``snapshots/<env steps>/wmrmoe_policy.pt``: the policy at the planner's start and every ``--snapshot-every``
  env steps (what ``wmrmoe eval --policy`` takes), for curves of evaluated checkpoints.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

from wmrmoe_ray.baselines.config import ALGOS, PLANNER_ALGOS, method_overlay
from wmrmoe_ray.cli.common import (
    UsageError,
    add_assignments,
    load_config_file,
    parse_assignments,
    versions,
)
from wmrmoe_ray.core.strict_config import ConfigError, deep_merge

RESULT_COLUMNS = {  # results.parquet column -> path in the RLlib result dict
    "env_steps": ("wmrmoe/env_steps",),
    "learner_updates": ("wmrmoe/learner_updates",),
    "SR": ("env_runners", "env/success"),
    "AER": ("env_runners", "episode_return_mean"),
    "AEC": ("env_runners", "env/cost"),
    "AS": ("env_runners", "env/speed"),
    "ATD": ("env_runners", "env/distance"),
    "crash": ("env_runners", "env/crash"),
    "departure": ("env_runners", "env/departure"),
    "episodes": ("env_runners", "num_episodes_lifetime"),
    "w_rl": ("env_runners", "planner/w_rl"),
    "w_memory": ("env_runners", "planner/w_memory"),
    "w_rule": ("env_runners", "planner/w_rule"),
    "elite_rl": ("env_runners", "planner/elite_rl"),
    "elite_memory": ("env_runners", "planner/elite_memory"),
    "elite_rule": ("env_runners", "planner/elite_rule"),
    "uncertainty": ("env_runners", "planner/uncertainty"),
    "feasible_frac": ("env_runners", "planner/feasible_frac"),
    "shielded": ("env_runners", "planner/shielded"),
    "planned_frac": ("env_runners", "planner/planned_frac"),
    "lambda": ("wmrmoe/lambda",),
    "wm_loss": ("learners", "default_policy", "wm/loss"),
    "wm_cost_mae": ("learners", "default_policy", "wm/cost_mae"),
    "actor_loss": ("learners", "default_policy", "actor/loss"),
    "critic_loss": ("learners", "default_policy", "critic/loss"),
    "router_loss": ("learners", "default_policy", "router/loss"),
    "skipped_updates": ("learners", "default_policy", "learner/skipped_updates"),
    "runner_restarts": ("wmrmoe/runner_restarts",),
    "staged_episodes": ("wmrmoe/staged_episodes",),
    "replay_steps": ("wmrmoe/replay_steps",),
    "replay_bytes_per_step": ("wmrmoe/replay_bytes_per_step",),
    "sample_s": ("wmrmoe/sample_s",),
    "learn_s": ("wmrmoe/learn_s",),
    "ingest_s": ("wmrmoe/ingest_s",),
    "sync_s": ("wmrmoe/sync_s",),
    "updates_this_iter": ("wmrmoe/updates_this_iter",),
    "iter_s": ("wmrmoe/iter_s",),
    "sampling_utilisation": ("wmrmoe/sampling_utilisation",),
    "learning_utilisation": ("wmrmoe/learning_utilisation",),
    "runner_utilisation": ("wmrmoe/runner_utilisation",),
}
# where a baseline reports a column under another name (RLlib's own learner metrics)
ALGO_COLUMNS: dict[str, dict[str, tuple[str, ...]]] = {
    "sac": {
        "actor_loss": ("learners", "default_policy", "policy_loss"),
        "critic_loss": ("learners", "default_policy", "qf_loss"),
    },
}
ALGO_COLUMNS["sac-lag"] = ALGO_COLUMNS["cvpo"] = ALGO_COLUMNS["sac"]  # (safedreamer: the method's)
ALGO_COLUMNS["dreamerv3"] = {
    "wm_loss": ("learners", "default_policy", "WORLD_MODEL_L_total"),
    "actor_loss": ("learners", "default_policy", "ACTOR_L_total"),
    "critic_loss": ("learners", "default_policy", "CRITIC_L_total"),
}


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train WM-RMoE (env runners plan, a central learner trains)",
        description="Train WM-RMoE on RLlib. Progress on screen; checkpoints, per-iteration results "
        "(Parquet) and the resolved config under --out.",
    )
    p.add_argument(
        "--algo",
        default="wmrmoe",
        choices=ALGOS,
        help="what to train: wmrmoe (the method, default) or a baseline (safedreamer: SafeDreamer's "
        "OSRP-Lag on our world model, one-Gaussian constrained CEM seeded by the Lagrangian actor; sac: "
        "RLlib's SAC; sac-lag: SAC with a cost critic and a Lagrange multiplier on the episode cost; "
        "cvpo: CVPO's E- and M-steps on SAC-Lag's critics; dreamerv3: RLlib's DreamerV3); "
        "--preset then gives the baseline's sizes and --method-set its keys (e.g. sac.actor_lr=1e-4)",
    )
    p.add_argument("--preset", default="cpu", help="debug | cpu | paper (default: cpu)")
    p.add_argument("--stop-env-steps", type=int, required=True, help="stop after this many env steps")
    p.add_argument("--num-env-runners", type=int, default=1, help="remote env runner actors (default 1)")
    p.add_argument(
        "--num-envs-per-runner",
        type=int,
        default=1,
        help="envs per runner, planned for in one batched call (default 1; the README run uses 4)",
    )
    p.add_argument("--rollout-fragment-length", type=int, default=50, help="steps per env per sample")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--address", default=None, help="existing Ray cluster; default: a local Ray")
    p.add_argument("--resume", action="store_true", help="continue from --out/checkpoint")
    p.add_argument(
        "--trust-checkpoint",
        action="store_true",
        help="--resume a checkpoint whose SHA-256 manifest is missing or does not match (its pickled "
        "state runs code when loaded: only one you trust)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an earlier run in --out")
    p.add_argument("--learner-device", choices=("cpu", "cuda"), default="cpu")
    p.add_argument(
        "--learner-threads",
        type=int,
        default=1,
        help="the learner's torch threads (default 1: the cpu preset's networks gain nothing from a "
        "second thread, and it takes the core the planning runners need; 0: torch's default)",
    )
    p.add_argument("--gpus-per-env-runner", type=float, default=0.0, help="fractional GPUs per runner")
    p.add_argument(
        "--rollout-resource",
        default="",
        help="custom Ray resource each env runner needs, e.g. `rollout` (places runners on the nodes "
        "that carry it; cluster.yaml's cpu_rollout nodes do)",
    )
    p.add_argument("--method-config", default=None, help="YAML file of method overrides")
    add_assignments(
        p,
        "--method-set",
        dest="method_set",
        help="method override, e.g. --method-set planner.horizon=15 (repeatable)",
        what="method overrides KEY=VALUE",
    )
    p.add_argument(
        "--env-set",
        action="append",
        metavar="KEY=VALUE",
        help="env config override, e.g. --env-set density=high (repeatable)",
    )
    p.add_argument("--seed", type=int, default=None, help="training seed (method training.seed)")
    p.add_argument(
        "--safety-layer",
        choices=("off", "rule"),
        default=None,
        help="'rule': train with the opt-in rule safety layer around the planner's action (not the "
        "method: hand rules, core/safety.py; method key safety.layer); default: the preset's (off)",
    )
    p.add_argument("--checkpoint-every", type=int, default=10, help="iterations between checkpoints")
    p.add_argument(
        "--snapshot-every",
        type=int,
        default=25_000,
        help="env steps between policy snapshots kept under --out/snapshots/ENV_STEPS/ (one also at "
        "the planner's start; each is a wmrmoe_policy.pt that `wmrmoe eval --policy` takes; 0: none) "
        "(default: %(default)s)",
    )
    p.add_argument(
        "--overlap-sampling",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="pipelined sampling: the env runners sample while the learner updates (default); "
        "--no-overlap-sampling samples one fragment per runner, then learns",
    )
    p.add_argument(
        "--save-replay",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="include the replay buffer in checkpoints (default; about 225 bytes per stored env step, 25 MB "
        "at 110 000 steps); --no-save-replay: smaller checkpoints, and --resume restarts from an "
        "empty replay",
    )
    p.add_argument("--quiet", action="store_true", help="no per-iteration progress lines")
    p.set_defaults(func=cmd_train)


def prepare_train(args: argparse.Namespace) -> dict[str, Any]:
    """Validate everything; no Ray started."""
    from wmrmoe_ray.cluster import check_address
    from wmrmoe_ray.core.config import MethodConfig, without_execution_keys
    from wmrmoe_ray.envs.config import CMDPConfig
    from wmrmoe_ray.eval.seeds import check_training_seed

    if args.stop_env_steps < 1:
        raise UsageError(f"--stop-env-steps {args.stop_env_steps}: give at least 1.")
    if args.num_env_runners < 0:
        raise UsageError(f"--num-env-runners {args.num_env_runners}: give 0 or more.")
    if args.num_envs_per_runner < 1:
        raise UsageError(f"--num-envs-per-runner {args.num_envs_per_runner}: give at least 1.")
    if args.rollout_fragment_length < 1:
        raise UsageError(f"--rollout-fragment-length {args.rollout_fragment_length}: give at least 1.")
    if args.checkpoint_every < 1:
        raise UsageError(f"--checkpoint-every {args.checkpoint_every}: give at least 1.")
    if args.snapshot_every < 0:
        raise UsageError(f"--snapshot-every {args.snapshot_every}: give 0 (none) or more env steps.")
    if args.learner_threads < 0:
        raise UsageError(
            f"--learner-threads {args.learner_threads}: give 1 or more, or 0 for torch's default."
        )
    if not 0.0 <= args.gpus_per_env_runner <= 1.0:
        raise UsageError(f"--gpus-per-env-runner {args.gpus_per_env_runner}: give a fraction in [0, 1].")
    overrides = deep_merge(
        load_config_file(args.method_config, "--method-config", "method overrides"),
        parse_assignments(args.method_set, "--method-set", "planner.horizon=15"),
    )
    if args.seed is not None:
        try:
            check_training_seed(args.seed)
        except ValueError as exc:
            raise UsageError(f"--seed {args.seed}: {exc}") from None
        overrides = deep_merge(overrides, {"training": {"seed": args.seed}})
    algo = getattr(args, "algo", "wmrmoe")
    if algo not in PLANNER_ALGOS and args.safety_layer not in (None, "off"):
        raise UsageError(
            f"--safety-layer {args.safety_layer}: the rule safety layer wraps WM-RMoE's planner; "
            f"--algo {algo} has none. Drop --safety-layer, or train --algo wmrmoe."
        )
    if args.safety_layer is not None and algo in PLANNER_ALGOS:
        overrides = deep_merge(overrides, {"safety": {"layer": args.safety_layer}})
    if algo in PLANNER_ALGOS:  # the method, or a baseline made of its parts (its overlay first)
        method = MethodConfig.from_preset(args.preset, deep_merge(method_overlay(algo), overrides))
    else:
        from wmrmoe_ray.baselines.config import baseline_config

        try:
            method = baseline_config(algo, args.preset, overrides)
        except ConfigError as exc:
            raise UsageError(f"--algo {algo}: {exc}") from None
    env_cfg = CMDPConfig.from_dict(parse_assignments(args.env_set, "--env-set"))
    out = Path(args.out)
    ckpt = out / "checkpoint"
    resume_from = None
    if args.resume:
        if args.overwrite:
            raise UsageError("--resume and --overwrite contradict each other; pick one.")
        resume_from = resume_checkpoint(ckpt, trust=args.trust_checkpoint)
        saved = json.loads((out / "config.json").read_text())
        saved_algo = saved.get("algo", "wmrmoe")
        if saved_algo != algo:
            raise UsageError(
                f"--resume: {out} holds a run of --algo {saved_algo}, not {algo}; resume it with "
                f"--algo {saved_algo}, or start a new --out."
            )
        if algo in PLANNER_ALGOS:
            saved_method = MethodConfig.from_saved(saved["method"]).to_dict()  # older layouts migrated
        else:
            saved_method = saved["method"]
        # the execution settings (the kernel) may change on resume: the same plans either way
        method_differs = without_execution_keys(saved_method) != without_execution_keys(method.to_dict())
        if method_differs or saved["env_config"] != env_cfg.to_dict():
            raise UsageError(
                f"--resume: the method or env config differs from the one saved in {out}/config.json; "
                "resume with the same --preset/--method-set/--env-set, or start a new --out."
            )
    elif ((out / "results.parquet").exists() or ckpt.exists()) and not args.overwrite:
        raise UsageError(
            f"--out {str(out)!r} already holds a run; pass --resume to continue it, --overwrite to "
            "replace it, or choose another directory."
        )
    if args.learner_device == "cuda" and args.address is None:
        import torch

        if not torch.cuda.is_available():
            raise UsageError("--learner-device cuda: this machine has no CUDA GPU; use --learner-device cpu.")
    check_address(args.address)
    return {"method": method, "env_cfg": env_cfg, "out": out, "ckpt": ckpt, "resume_from": resume_from}


PREVIOUS_SUFFIX = ".prev"  # the checkpoint before the newest (save_checkpoint keeps two)


def _check_checkpoint(ckpt: Path, trust: bool = False) -> None:
    from wmrmoe_ray.rllib.manifest import ManifestError, verify_manifest
    from wmrmoe_ray.rllib.policy_file import POLICY_FILE, load_policy_payload

    if not ckpt.is_dir() or not (ckpt / POLICY_FILE).is_file():
        raise UsageError(
            f"--resume: no checkpoint at {str(ckpt)!r}; run without --resume to start training there."
        )
    if not (ckpt.parent / "config.json").is_file():
        raise UsageError(f"--resume: {ckpt.parent}/config.json is missing; the run directory is incomplete.")
    try:
        load_policy_payload(str(ckpt))
    except ValueError as exc:
        raise UsageError(f"--resume: {exc}") from None
    if not any(ckpt.glob("*.pkl")) and not any(ckpt.glob("*.json")):
        raise UsageError(f"--resume: {ckpt} is not an RLlib checkpoint (no state files).")
    if not trust:
        try:
            verify_manifest(ckpt)
        except ManifestError as exc:
            raise UsageError(f"--resume: {exc}") from None


def build_config(method: Any, env_cfg: Any, args: argparse.Namespace) -> Any:
    from wmrmoe_ray.envs import ENV_ID

    algo = getattr(args, "algo", "wmrmoe")
    if algo not in PLANNER_ALGOS:
        return _baseline_config(algo, method, env_cfg, args)
    from wmrmoe_ray.rllib.algorithm import WMRMoEConfig

    cfg = (
        WMRMoEConfig()
        .environment(ENV_ID, env_config=env_cfg.to_dict())
        .env_runners(
            num_env_runners=args.num_env_runners,
            num_envs_per_env_runner=args.num_envs_per_runner,
            rollout_fragment_length=args.rollout_fragment_length,
            num_gpus_per_env_runner=args.gpus_per_env_runner,
            custom_resources_per_env_runner={args.rollout_resource: 1} if args.rollout_resource else {},
        )
        .training(
            preset=args.preset,
            method=_diff(method.to_dict(), args.preset),
            overlap_sampling=args.overlap_sampling,
            save_replay=args.save_replay,
            learner_threads=args.learner_threads or None,
        )
        .learners(num_learners=0, num_gpus_per_learner=1 if args.learner_device == "cuda" else 0)
        .debugging(seed=method.training.seed, log_level="ERROR")
        .reporting(metrics_num_episodes_for_smoothing=100)
    )
    cfg.algo_name = algo  # named in the policy file: what wmrmoe eval labels the rows with
    return cfg


def _baseline_config(algo: str, method: Any, env_cfg: Any, args: argparse.Namespace) -> Any:
    """A baseline's RLlib config: the same env, env runners and learner placement as the method's."""
    from wmrmoe_ray.baselines.build import baseline_algo_config

    return baseline_algo_config(
        algo,
        method,
        env_cfg.to_dict(),
        num_env_runners=args.num_env_runners,
        num_envs_per_runner=args.num_envs_per_runner,
        rollout_fragment_length=args.rollout_fragment_length,
        custom_resources={args.rollout_resource: 1} if args.rollout_resource else {},
        gpus_per_env_runner=args.gpus_per_env_runner,
        learner_gpus=1 if args.learner_device == "cuda" else 0,
        save_replay=args.save_replay,
        learner_threads=args.learner_threads or None,
    )


def _diff(full: dict[str, Any], preset: str) -> dict[str, Any]:
    """The overrides that turn ``preset`` into ``full`` (so the config is rebuilt identically)."""
    from wmrmoe_ray.core.config import MethodConfig

    base = MethodConfig.from_preset(preset).to_dict()
    out: dict[str, Any] = {}
    for section, values in full.items():
        changed = {k: v for k, v in values.items() if base[section].get(k) != v}
        if changed:
            out[section] = changed
    return out


def _get(result: dict[str, Any], path: tuple[str, ...]) -> float:
    node: Any = result
    for key in path:
        if not isinstance(node, dict) or key not in node:
            return math.nan
        node = node[key]
    try:
        return float(node)
    except (TypeError, ValueError):
        return math.nan


def result_row(result: dict[str, Any], wall_s: float, algo: str = "wmrmoe") -> dict[str, float]:
    row = {"iteration": float(result.get("training_iteration", math.nan)), "wall_s": wall_s}
    columns = {**RESULT_COLUMNS, **ALGO_COLUMNS.get(algo, {})}
    for name, path in columns.items():
        row[name] = _get(result, path)
    row["SR"] = row["SR"] * 100.0 if not math.isnan(row["SR"]) else math.nan
    return row


def rows_up_to(rows: list[dict[str, float]], iteration: int) -> tuple[list[dict[str, float]], int]:
    """The results rows of iterations ``<= iteration`` (a checkpoint's), and how many were dropped:
    rows written after the last checkpoint would otherwise appear twice after ``--resume``."""
    kept = [r for r in rows if not r.get("iteration", 0) > iteration]
    return kept, len(rows) - len(kept)


def save_checkpoint(algo: Any, ckpt: Path) -> None:
    """Write the checkpoint to ``checkpoint.tmp``, then rotate it in: the one it replaces becomes
    ``checkpoint.prev``, so the two newest are kept and a crash at any point of a save leaves one
    that :func:`resume_checkpoint` finds (``checkpoint``, or ``checkpoint.prev`` between the renames).
    """
    from wmrmoe_ray.rllib.manifest import write_manifest

    tmp = ckpt.with_name(ckpt.name + ".tmp")
    prev = ckpt.with_name(ckpt.name + PREVIOUS_SUFFIX)
    if tmp.exists():
        shutil.rmtree(tmp)
    algo.save_to_path(str(tmp.resolve()))  # WMRMoE adds wmrmoe_policy.pt
    write_manifest(tmp)  # --resume checks it before unpickling (rllib/manifest.py)
    if ckpt.exists():
        if prev.exists():
            shutil.rmtree(prev)
        ckpt.rename(prev)
    tmp.rename(ckpt)


def _interrupt_on_signals() -> Any:
    """SIGTERM and SIGINT end training as Ctrl-C does (checkpoint and results saved, exit 130),
    also where a background start (``nohup ... &``) left SIGINT ignored; returns the undo."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt(signal.Signals(signum).name)

    before = {sig: signal.signal(sig, interrupt) for sig in (signal.SIGTERM, signal.SIGINT)}

    def restore() -> None:
        for sig, handler in before.items():
            signal.signal(sig, handler)

    return restore


def _save(algo: Any, ckpt: Path, out: Path, rows: list[dict[str, float]]) -> None:
    """The results rows first, then the checkpoint: a crash between the two leaves rows past the
    checkpoint, which ``--resume`` drops (:func:`rows_up_to`), never a gap."""
    from wmrmoe_ray.rllib.results import write_results

    write_results(out / "results.parquet", rows)  # a fixed schema with units (rllib/results.py)
    save_checkpoint(algo, ckpt)


def resume_checkpoint(ckpt: Path, trust: bool = False) -> Path:
    """The checkpoint ``--resume`` restores: ``ckpt``, or where it is missing (a save cut between
    its two renames) the one kept before it (``checkpoint.prev``; ``checkpoint.old`` of older
    versions), said on stderr. A ``ckpt`` that exists but fails its checks is refused, never
    passed over for an older one."""
    if not ckpt.exists():
        for suffix in (PREVIOUS_SUFFIX, ".old"):
            alt = ckpt.with_name(ckpt.name + suffix)
            if alt.is_dir():
                _check_checkpoint(alt, trust)
                print(
                    f"--resume: {ckpt} is missing (a save was interrupted); resuming from the one "
                    f"before it, {alt}.",
                    file=sys.stderr,
                )
                return alt
    _check_checkpoint(ckpt, trust)
    return ckpt


def snapshot_marks(stop: int, every: int, planner_start: int) -> list[int]:
    """Env-step marks at which a policy snapshot is kept: every ``every`` steps and the planner's start."""
    marks = set(range(every, stop + 1, every)) if every > 0 else set()
    if every > 0 and 0 < planner_start < stop:
        marks.add(planner_start)
    return sorted(marks)


def save_snapshot(ckpt: Path, out: Path, env_steps: int) -> Path:
    """Copy the checkpoint's policy file to ``out/snapshots/<env_steps>/`` (atomically)."""
    from wmrmoe_ray.rllib.policy_file import POLICY_FILE

    dest = out / "snapshots" / f"{env_steps:07d}"
    dest.mkdir(parents=True, exist_ok=True)
    tmp = dest / (POLICY_FILE + ".tmp")
    shutil.copyfile(ckpt / POLICY_FILE, tmp)
    tmp.replace(dest / POLICY_FILE)
    return dest


def cmd_train(args: argparse.Namespace) -> int:
    from wmrmoe_ray.cluster import init_ray
    from wmrmoe_ray.eval.outputs import read_parquet_records, write_json

    plan = prepare_train(args)
    method, env_cfg, out, ckpt = plan["method"], plan["env_cfg"], plan["out"], plan["ckpt"]
    if args.overwrite and out.exists():
        for name in ("results.parquet", "config.json"):
            if (out / name).exists():
                (out / name).unlink()
        for name in ("", PREVIOUS_SUFFIX, ".tmp"):
            if ckpt.with_name(ckpt.name + name).exists():
                shutil.rmtree(ckpt.with_name(ckpt.name + name))
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, float]] = []
    if args.resume and (out / "results.parquet").exists():
        rows = read_parquet_records(out / "results.parquet")
    if not args.resume:
        write_json(
            out / "config.json",
            {
                "algo": getattr(args, "algo", "wmrmoe"),
                "method": method.to_dict(),
                "env_config": env_cfg.to_dict(),
                "preset": args.preset,
                "runners": {
                    "num_env_runners": args.num_env_runners,
                    "num_envs_per_runner": args.num_envs_per_runner,
                    "rollout_fragment_length": args.rollout_fragment_length,
                    "overlap_sampling": args.overlap_sampling,
                },
                "learner_device": args.learner_device,
                "learner_threads": args.learner_threads,
                "argv": sys.argv,
                "versions": versions(),
            },
        )
    num_cpus = max(os.cpu_count() or 1, args.num_env_runners + 1)
    ray = init_ray(args.address, num_cpus=num_cpus)
    algo = None
    t_start = time.perf_counter()
    wall_offset = rows[-1]["wall_s"] if rows else 0.0
    restore_signals = _interrupt_on_signals()
    try:
        algo = build_config(method, env_cfg, args).build_algo()
        if not args.quiet:
            algo.progress = lambda msg: print(msg, file=sys.stderr, flush=True)
        if args.resume:
            algo.restore_from_path(str(plan["resume_from"].resolve()))
            print(
                f"resumed from {plan['resume_from']} at {algo._env_steps} env steps, "
                f"iteration {algo.iteration}",
                file=sys.stderr,
            )
            if not algo.replay_restored:
                print(
                    "--resume: this checkpoint holds no replay (it was saved with --no-save-replay); "
                    "training continues from an empty replay, so the world model first learns again "
                    "from new steps only.",
                    file=sys.stderr,
                )
            rows, dropped = rows_up_to(rows, algo.iteration)
            if dropped:
                print(
                    f"--resume: {dropped} results row(s) after the checkpoint's iteration "
                    f"{algo.iteration} dropped (they are trained again)",
                    file=sys.stderr,
                )
        _record_placement(algo, out, ray)
        last_steps, last_t = algo._env_steps, time.perf_counter()
        planner_start = getattr(method.training, "planner_start_steps", 0)  # baselines: no planner
        marks = [
            m
            for m in snapshot_marks(args.stop_env_steps, args.snapshot_every, planner_start)
            if m > algo._env_steps
        ]
        while algo._env_steps < args.stop_env_steps:
            result = algo.train()
            now = time.perf_counter()
            row = result_row(result, wall_offset + now - t_start, getattr(args, "algo", "wmrmoe"))
            row["steps_per_s"] = (algo._env_steps - last_steps) / max(now - last_t, 1e-9)
            row["time"] = datetime.datetime.now(datetime.UTC)
            last_steps, last_t = algo._env_steps, now
            rows.append(row)
            if not args.quiet:
                print(_progress(row, args.stop_env_steps), file=sys.stderr, flush=True)
            crossed = bool(marks) and algo._env_steps >= marks[0]
            if algo.iteration % args.checkpoint_every == 0 or crossed:
                _save(algo, ckpt, out, rows)
            if crossed:  # the first checkpoint at or after the mark
                save_snapshot(ckpt, out, int(algo._env_steps))
                marks = [m for m in marks if m > algo._env_steps]
        _save(algo, ckpt, out, rows)
    except KeyboardInterrupt:
        if algo is not None:
            _save(algo, ckpt, out, rows)
            print(
                f"interrupted; checkpoint and results saved in {out} (continue with --resume)",
                file=sys.stderr,
            )
        return 130
    except Exception as exc:
        from wmrmoe_ray.rllib.algorithm import RunnersDownError
        from wmrmoe_ray.rllib.learner import NonFiniteLossError

        stops = (NonFiniteLossError, RunnersDownError)
        cause = exc if isinstance(exc, stops) else getattr(exc, "cause", None)
        if not isinstance(cause, stops) or algo is None:
            raise
        _save(algo, ckpt, out, rows)  # skipped updates applied nothing; no runner, nothing sampled
        print(f"wmrmoe train: {cause}\ncheckpoint and results saved in {out}.", file=sys.stderr)
        return 1
    finally:
        restore_signals()
        if algo is not None:
            algo.stop()
        ray.shutdown()
    print(
        f"trained to {int(rows[-1]['env_steps'])} env steps in {rows[-1]['wall_s']:.0f} s; "
        f"checkpoint {ckpt}, results {out / 'results.parquet'}"
    )
    return 0


def _runner_location(runner: Any) -> dict[str, Any]:
    import socket

    import ray

    return {
        "worker_index": int(runner.worker_index),
        "node_id": ray.get_runtime_context().get_node_id(),
        "node_ip": ray.util.get_node_ip_address(),
        "hostname": socket.gethostname(),
        "pid": os.getpid(),
    }


def runner_locations(algo: Any) -> list[dict[str, Any]]:
    """Worker index, node id and IP, hostname and pid of each remote env runner, by index."""
    found = algo.env_runner_group.foreach_env_runner(_runner_location, local_env_runner=False) or []
    return sorted(found, key=lambda r: r["worker_index"])


def _record_placement(algo: Any, out: Path, ray: Any) -> None:
    """Where the env runners and the learner run: printed, and appended to ``placement.json``."""
    from wmrmoe_ray.eval.outputs import write_json

    runners = runner_locations(algo)
    entry = {
        "started_at_env_steps": int(algo._env_steps),
        "learner": {
            "node_id": ray.get_runtime_context().get_node_id(),
            "node_ip": ray.util.get_node_ip_address(),
        },
        "env_runners": runners,
        "cluster_nodes": sum(1 for n in ray.nodes() if n.get("Alive")),
    }
    path = out / "placement.json"
    history = []
    if path.exists():
        try:
            history = json.loads(path.read_text())
        except ValueError:
            history = []
    write_json(path, [*history, entry])
    nodes = sorted({r["node_id"][:8] for r in runners})
    print(
        f"{len(runners)} env runner(s) on {len(nodes)} of {entry['cluster_nodes']} node(s): "
        + ", ".join(
            f"#{r['worker_index']} {r['node_ip']} ({r['node_id'][:8]})" for r in entry["env_runners"]
        ),
        file=sys.stderr,
    )


def _progress(row: dict[str, float], stop: int) -> str:
    def f(x: float, fmt: str = "{:.1f}") -> str:
        return "-" if math.isnan(x) else fmt.format(x)

    return (
        f"iter {int(row['iteration']):4d} | env steps {int(row['env_steps']):>8d}/{stop} "
        f"| {f(row['steps_per_s'])} steps/s | SR {f(row['SR'])}% | AER {f(row['AER'])} "
        f"| AEC {f(row['AEC'], '{:.2f}')} | lambda {f(row['lambda'], '{:.3f}')} "
        f"| w rl/mem/rule {f(row['w_rl'], '{:.2f}')}/{f(row['w_memory'], '{:.2f}')}/"
        f"{f(row['w_rule'], '{:.2f}')} | updates {f(row['learner_updates'], '{:.0f}')}"
    )
