"""``wmrmoe tune FILE``: train every cell on Ray Tune, evaluate, aggregate into one table.

Layout under ``--out`` (default ``runs/<name>``):
- ``tune/<name>/``: Tune's experiment (trial checkpoints; ``--resume`` restores it: finished trials
  are not rerun, unfinished ones continue from their last checkpoint);
- ``eval/<trial>.parquet``: the harness's per-episode records of each trial's final checkpoint
  (cached, so a resumed sweep evaluates only what is missing);
- ``episodes.parquet`` (all records), ``results.parquet`` (one row per cell x density),
  ``summary.md`` (the paper's layout, mean +- std over seeds), ``sweep.json`` (spec, criteria,
  best cell and front for searches, runner nodes, wall time).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from wmrmoe_ray.eval.outputs import (
    append_partial_job,
    read_parquet_records,
    read_partial_jobs,
    write_json,
    write_parquet,
    write_text,
)
from wmrmoe_ray.tune.spec import SEED_KEY, SweepSpec, cell_configs, cell_label, cell_options, spec_dict


def param_space(spec: SweepSpec) -> dict[str, Any]:
    from ray import tune

    cell: dict[str, Any] = {k: tune.grid_search(list(v)) for k, v in spec.grid.items()}
    if spec.search is not None:
        s = spec.search
        cell[s.param] = tune.loguniform(s.low, s.high) if s.log else tune.uniform(s.low, s.high)
    return {"spec": spec_dict(spec), "cell": cell}


def trial_cpus(spec: SweepSpec) -> int:
    """Logical CPUs one training trial reserves (:func:`trial_resources`): its learner's and one
    per env runner."""
    return 1 + int(spec.runners.num_env_runners)


def trial_resources(spec: SweepSpec) -> Any:
    from ray import tune

    runner: dict[str, float] = {"CPU": 1.0}
    if spec.runners.rollout_resource:
        runner[spec.runners.rollout_resource] = 1.0
    return tune.PlacementGroupFactory([{"CPU": 1.0}] + [runner] * spec.runners.num_env_runners)


def is_uri(storage: str) -> bool:
    return "://" in storage


def run_train_sweep(
    spec: SweepSpec, out: Path, *, resume: bool, progress: bool = True, storage: str | None = None
) -> list[dict[str, Any]]:
    """Fit (or resume) the Tune experiment; returns one dict per trial with its final checkpoint
    (a local path: from a URI ``storage`` each final checkpoint is downloaded under ``out``)."""
    from ray import tune

    from wmrmoe_ray.tune.trial import train_trial

    root: Any = (out / "tune").resolve() if storage is None else storage
    if storage is not None and not is_uri(storage):
        root = Path(storage).resolve()
    trainable = tune.with_resources(train_trial, trial_resources(spec))
    exp_dir: Any = f"{str(root).rstrip('/')}/{spec.name}" if is_uri(str(root)) else root / spec.name
    if resume:
        if not tune.Tuner.can_restore(str(exp_dir)):
            raise FileNotFoundError(
                f"--resume: no Tune experiment at {exp_dir}; run without --resume to start the sweep."
            )
        tuner = tune.Tuner.restore(
            str(exp_dir), trainable=trainable, resume_unfinished=True, resume_errored=True
        )
    else:
        tuner = tune.Tuner(
            trainable,
            param_space=param_space(spec),
            tune_config=tune.TuneConfig(
                num_samples=spec.search.num_samples if spec.search else 1,
                max_concurrent_trials=spec.max_concurrent_trials or None,
                search_alg=search_algorithm(spec),
            ),
            run_config=tune.RunConfig(
                name=spec.name,
                storage_path=str(root),
                checkpoint_config=tune.CheckpointConfig(num_to_keep=2),
                failure_config=tune.FailureConfig(max_failures=1),
                verbose=1 if progress else 0,
            ),
        )
    trials = collect_trials(tuner.fit())
    if storage is not None and is_uri(storage):
        _download_final_checkpoints(trials, out)
    for trial in trials:
        trial.pop("_checkpoint", None)
    return trials


def _download_final_checkpoints(trials: list[dict[str, Any]], out: Path) -> None:
    """Each trial's final checkpoint from the storage URI to ``out/checkpoints/<trial>`` (the
    harness reads a local directory and sends the policy to its actors through Ray)."""
    for trial in trials:
        ckpt = trial.get("_checkpoint")
        if ckpt is not None and not trial.get("failed"):
            local = out / "checkpoints" / trial["trial_id"]
            if not local.exists():
                ckpt.to_directory(str(local))
            trial["checkpoint"] = str(local)


def search_algorithm(spec: SweepSpec) -> Any:
    """Tune's random search seeded by ``search.seed`` (a sweep's d_H samples are reproducible), or
    None (Tune's default) for a grid."""
    if spec.search is None:
        return None
    from ray.tune.search.basic_variant import BasicVariantGenerator

    return BasicVariantGenerator(random_state=spec.search.seed)


def collect_trials(grid: Any) -> list[dict[str, Any]]:
    """One dict per trial of a Tune result grid; a trial that failed for good (after Tune's retry
    from its checkpoint) is kept with ``failed`` and its error, so the others still aggregate."""
    trials = []
    for result in grid:
        cell = dict(result.config["cell"])
        if result.error is not None:
            trials.append(
                {
                    "trial_id": os.path.basename(result.path),
                    "cell": cell,
                    "checkpoint": None,
                    "failed": True,
                    "error": f"{type(result.error).__name__}: {result.error}"[:2000],
                    "metrics": {},
                }
            )
            continue
        trials.append(
            {
                "trial_id": os.path.basename(result.path),
                "cell": cell,
                "checkpoint": result.checkpoint.path if result.checkpoint else None,
                "_checkpoint": result.checkpoint,  # the Checkpoint (its filesystem too), not saved
                "metrics": {
                    k: result.metrics.get(k)
                    for k in (
                        "env_steps",
                        "SR",
                        "AER",
                        "AEC",
                        "lambda",
                        "runner_nodes",
                        "trial_node",
                        "wall_s",
                    )
                },
            }
        )
    return trials


def evaluate_trials(
    spec: SweepSpec, out: Path, trials: list[dict[str, Any]], workers: int, progress: bool = True
) -> list[dict[str, Any]]:
    """Harness evaluation of each trial's final checkpoint at every density (cached per trial,
    :func:`_cached_run`)."""
    from wmrmoe_ray.eval.harness import make_tasks
    from wmrmoe_ray.eval.policies import resolve

    cache = out / "eval"
    cache.mkdir(parents=True, exist_ok=True)
    records: list[dict[str, Any]] = []
    for trial in trials:
        if trial.get("failed"):
            continue
        steps = (trial.get("metrics") or {}).get("env_steps")
        if steps is not None and steps < spec.budget.stop_env_steps:  # an interrupted sweep's trial
            print(
                f"trial {trial['trial_id']} stopped at {int(steps)} of {spec.budget.stop_env_steps} env "
                "steps: not evaluated (--resume finishes it)",
                file=sys.stderr,
            )
            continue
        stem = cache / trial["trial_id"]
        if spec.budget.eval_episodes == 0 and not stem.with_suffix(".parquet").exists():
            continue
        if not trial["checkpoint"]:
            raise RuntimeError(f"trial {trial['trial_id']} left no checkpoint to evaluate")
        _, env_cfg = cell_configs(spec, trial["cell"])
        configs = [env_cfg.replace(density=_density_value(d)) for d in spec.budget.densities]
        tasks = make_tasks(configs, spec.budget.eval_episodes, spec.budget.seed_bank)
        recs = _cached_run(stem, lambda c=trial["checkpoint"]: resolve(c), tasks, workers, progress)
        for r in recs:
            r["trial_id"] = trial["trial_id"]
            r["cell"] = cell_label(trial["cell"])
            r["train_seed"] = int(trial["cell"].get(SEED_KEY, spec_seed(spec)))
            for k, v in trial["cell"].items():
                r[f"param_{k}"] = str(v)
        records.extend(recs)
    return records


def spec_seed(spec: SweepSpec) -> int:
    return int(spec.method.get("training", {}).get("seed", 0))


def _density_value(d: str) -> Any:
    return d if d in ("low", "medium", "high") else float(d)


def run_eval_sweep(spec: SweepSpec, out: Path, workers: int, progress: bool = True) -> list[dict[str, Any]]:
    """Every checkpoint, under every eval cell's policy options, at every density.

    Without a grid or search each checkpoint is its own cell (named by its policy label); with one,
    the cells are the grid's (:meth:`SweepSpec.eval_cells`) and checkpoint ``i`` is training seed
    ``i`` of each. Each (checkpoint, cell) run keeps its finished jobs in
    ``eval/<id>.partial.jsonl`` as they end and its records in ``eval/<id>.parquet``: a stopped
    sweep run again with ``--resume`` evaluates only what is missing.
    """
    from wmrmoe_ray.eval.harness import make_tasks
    from wmrmoe_ray.eval.policies import resolve

    cache = out / "eval"
    cache.mkdir(parents=True, exist_ok=True)
    records: list[dict[str, Any]] = []
    base_env = cell_configs(spec, {})[1]
    configs = [base_env.replace(density=_density_value(d)) for d in spec.budget.densities]
    tasks = make_tasks(configs, spec.budget.eval_episodes, spec.budget.seed_bank)
    varied = bool(spec.grid or spec.search)
    cells = spec.eval_cells() if varied else [{}]
    for j, cell in enumerate(cells):
        for i, ckpt in enumerate(spec.checkpoints):
            policy = dataclasses.replace(resolve(ckpt), options=cell_options(cell))
            run_id = f"checkpoint_{i}" + (f"_cell_{j}" if varied else "")
            recs = _cached_run(cache / run_id, lambda p=policy: p, tasks, workers, progress)
            for r in recs:
                r["trial_id"] = run_id
                r["cell"] = cell_label(cell) if varied else policy.label
                r["train_seed"] = i if varied else 0
                r["checkpoint"] = ckpt
                for k, v in cell.items():
                    r[f"param_{k}"] = str(v)
            records.extend(recs)
    return records


def _cached_run(
    stem: Path, policy: Callable[[], Any], tasks: list[Any], workers: int, progress: bool
) -> list[dict[str, Any]]:
    """The harness's records of ``policy()`` on ``tasks``, kept at ``stem.parquet``, with its
    finished jobs kept as they end at ``stem.partial.jsonl``: when the sweep runs again, a kept
    parquet is read back (the policy is not even resolved) and kept jobs are not run again."""
    from wmrmoe_ray.eval.harness import DEFAULT_BATCH, run_tasks

    final, partial = stem.with_suffix(".parquet"), stem.with_suffix(".partial.jsonl")
    if final.exists():
        return read_parquet_records(final)
    done = read_partial_jobs(partial) if partial.exists() else {}
    recs = run_tasks(
        policy(),
        tasks,
        workers,
        progress=progress,
        batch=DEFAULT_BATCH,
        done=done,
        on_job=lambda key, recs: append_partial_job(partial, key, recs),
    )
    write_parquet(final, recs)
    partial.unlink(missing_ok=True)
    return recs


def run_sweep(
    spec: SweepSpec,
    out: Path,
    *,
    resume: bool,
    workers: int,
    progress: bool = True,
    smoke: bool = False,
    storage: str | None = None,
) -> dict[str, Any]:
    """The whole sweep (Ray must be initialised); writes the outputs listed in the module doc."""
    from wmrmoe_ray.report.sweep_table import (
        aggregate_cells,
        best_and_front,
        check_criteria,
        paired_against,
        sweep_markdown,
    )

    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    if spec.kind == "eval":
        trials: list[dict[str, Any]] = []
        records = run_eval_sweep(spec, out, workers, progress)
    else:
        trials = run_train_sweep(spec, out, resume=resume, progress=progress, storage=storage)
        records = evaluate_trials(spec, out, trials, workers, progress)
    cells = aggregate_cells(records)
    criteria = check_criteria(spec, cells)
    best = best_and_front(spec, cells) if spec.objective else None
    paired = paired_against(records, spec.reference) if spec.reference else []
    write_parquet(out / "episodes.parquet", records)
    write_parquet(out / "results.parquet", cells)
    failed = [t for t in trials if t.get("failed")]
    summary = sweep_markdown(spec, cells, criteria, best, paired)
    if failed:
        summary += "\n## Failed trials (left out of the tables)\n\n" + "".join(
            f"- `{t['trial_id']}` ({cell_label(t['cell'])}): {t['error'].splitlines()[0]}\n" for t in failed
        )
    write_text(out / "summary.md", summary)
    nodes = sorted({n for t in trials for n in str(t["metrics"].get("runner_nodes") or "").split(",") if n})
    meta = {
        "spec": spec_dict(spec),
        "smoke": smoke,
        "trials": trials,
        "failed_trials": [t["trial_id"] for t in failed],
        "evaluations": sorted({str(r["trial_id"]) for r in records}) if spec.kind == "eval" else [],
        "criteria": criteria,
        "best": best,
        "paired": paired,
        "runner_nodes": nodes,
        "trial_nodes": sorted(
            {str(t["metrics"]["trial_node"]) for t in trials if t["metrics"].get("trial_node")}
        ),
        "wall_s": time.perf_counter() - t0,
        "argv": sys.argv,
    }
    write_json(out / "sweep.json", json.loads(json.dumps(meta, default=str)))
    return meta
