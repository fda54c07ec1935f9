"""``WMRMoEConfig`` (an AlgorithmConfig) and ``WMRMoE`` (an Algorithm) on RLlib's new API stack.

training_step:
1. sample ``rollout_fragment_length`` steps per env from every env runner (their RLModule plans);
2. stage the episode chunks and commit finished episodes to the sequence replay;
3. run as many learner updates as the training ratio owes (replayed steps per sampled env step);
4. sync the weights, lambda included (a module buffer), and the env-step count to the env runners
   (RLlib's own per-iteration connector-state sync is off: ``_send_env_steps``).

With ``overlap_sampling`` the env runners sample without pause: every runner has one fragment
request in flight, an iteration takes the fragments that are ready (waiting for at least one) and
asks their runners for the next at once, so sampling and learning run at the same time and no
runner waits for a slower one; the policy that samples is then up to one iteration behind the
learner (weights are synced fire-and-forget; a busy runner takes them after its fragment).
Without remote env runners (``num_env_runners=0``) there is nothing to pipeline and it samples
sequentially. ``WMRMoEConfig`` defaults to sequential sampling (deterministic given the seeds);
``wmrmoe train`` pipelines by default (``--no-overlap-sampling`` for sequential).
"""

from __future__ import annotations

import copy
import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import ray
from ray.rllib.algorithms.algorithm import Algorithm
from ray.rllib.algorithms.algorithm_config import AlgorithmConfig, NotProvided
from ray.rllib.connectors.common import AddStatesFromEpisodesToBatch
from ray.rllib.core.rl_module.rl_module import RLModuleSpec
from ray.rllib.execution.rollout_ops import synchronous_parallel_sample
from ray.rllib.policy.sample_batch import SampleBatch
from ray.rllib.utils.metrics import (
    ENV_RUNNER_RESULTS,
    LEARNER_RESULTS,
    NUM_ENV_STEPS_SAMPLED_LIFETIME,
)

from wmrmoe_ray.core.config import MethodConfig
from wmrmoe_ray.core.strict_config import ConfigError
from wmrmoe_ray.envs import ENV_ID
from wmrmoe_ray.rllib.callbacks import WMRMoECallbacks
from wmrmoe_ray.rllib.episodes import EpisodeStager, replay_columns
from wmrmoe_ray.rllib.learner import WMRMoETorchLearner
from wmrmoe_ray.rllib.module import WMRMoERLModule
from wmrmoe_ray.rllib.policy_file import save_policy
from wmrmoe_ray.rllib.replay import SequenceReplay

with warnings.catch_warnings():
    # Importing RLlib's dreamerv3 package builds its debugging env at import time, and gymnasium
    # warns about that env's float64 space bounds and observations: not about our env.
    warnings.simplefilter("ignore", UserWarning)
    from ray.rllib.algorithms.dreamerv3.utils.add_is_firsts_to_batch import AddIsFirstsToBatch

SAMPLE_TAG = "wmrmoe_sample"  # the tag of the pipelined sample requests (overlap_sampling)
STEPS_TAG = "wmrmoe_env_steps"  # the tag of the env-step count sent to the runners


def _env_steps_setter(steps: int) -> Any:
    def set_steps(runner: Any) -> None:
        # RLlib's runner passes t = its lifetime count (rounded to whole rounds) to the module
        runner.num_env_steps_sampled_lifetime = steps

    return set_steps


def _sample_with_metrics(runner: Any) -> tuple[list[Any], dict[str, Any], float, int]:
    """On an env runner: one fragment, its metrics, the seconds it took to sample and the runner's
    process id (a new one means Ray restarted the runner)."""
    import os

    t0 = time.perf_counter()
    episodes = runner.sample()
    return episodes, runner.get_metrics(), time.perf_counter() - t0, os.getpid()


def fetch_first_ready(
    group: Any, func: Any, tag: str, timeout_s: float = 1.0, runner_ids: list[int] | None = None
) -> list[tuple[int, Any]]:
    """Ask every idle runner of ``group`` (or of ``runner_ids``) for ``func`` (tag ``tag``), block
    until one request with that tag is ready, and return the ready ``(runner id, result)`` pairs
    (empty on a timeout).

    RLlib keeps at most ``max_requests_in_flight_per_env_runner`` = 1 request per runner and tag, so
    a busy runner is not asked again; the tag keeps these apart from RLlib's own asynchronous
    ``set_state`` calls of the weight sync. RLlib's ``fetch_ready_async_reqs`` waits for *all*
    in-flight requests or its timeout, and polling costs the driver CPU that the runners need on a
    small machine, so the first-ready wait reads the refs from RLlib's actor manager (a private
    table: ray is pinned to its minor version in constraints.txt).
    """
    group.foreach_env_runner_async(func, tag=tag, remote_worker_ids=runner_ids)
    table = group._worker_manager._in_flight_req_to_actor_id
    refs = [ref for ref, (t, _) in table.items() if t == tag]
    if refs:
        ray.wait(refs, num_returns=1, timeout=timeout_s)
    else:  # no runner to wait for (all unhealthy): wait, do not spin
        time.sleep(timeout_s)
    return group.fetch_ready_async_reqs(tags=tag, timeout_seconds=0.0)


def in_flight(group: Any, tag: str) -> dict[Any, int]:
    """``ref -> runner id`` of the requests with ``tag`` in flight (RLlib's private table, as above)."""
    table = group._worker_manager._in_flight_req_to_actor_id
    return {ref: actor_id for ref, (t, actor_id) in table.items() if t == tag}


class RunnersDownError(RuntimeError):
    """Every env runner stayed down for ``all_runners_down_timeout_s`` (pipelined sampling)."""


class WMRMoEConfig(AlgorithmConfig):
    """RLlib config of WM-RMoE. The method's settings are one strict section: ``method``."""

    def __init__(self, algo_class: type | None = None) -> None:
        super().__init__(algo_class=algo_class or WMRMoE)
        self.preset = "cpu"
        self.algo_name = (
            "wmrmoe"  # `wmrmoe train --algo` (safedreamer is this algorithm too), in the policy file
        )
        self.method: dict[str, Any] = MethodConfig.from_preset("cpu").to_dict()
        self.overlap_sampling = False
        self.save_replay = False
        # torch intra-op threads of the learner (its process: the driver with num_learners=0).
        # The cpu preset's small networks gain nothing from a second thread (bench.train
        # --mode learner --learner-threads 1,2: 4.64 / 4.24 updates/s on 1 thread, 4.24 / 4.20
        # on 2), and a second thread takes the core the planning runners need. None: torch default.
        self.learner_threads: int | None = 1
        self.env = ENV_ID
        self.rollout_fragment_length = 50
        self.num_env_runners = 1
        self.batch_mode = "truncate_episodes"
        # A planning env runner is slow; never drop its samples on a timeout (ANCHORS: RLlib's
        # default 60 s silently drops late samples). Ray's fault tolerance still restarts it.
        self.sample_timeout_s = None
        # Fault tolerance, explicit (docs/TRAINING.md "Env runner faults"): Ray restarts a dead
        # runner's process at once (RLlib passes max_restarts), RLlib brings it back into service
        # before the next iteration, after 5 s where it died of an exception inside sample().
        self.restart_failed_env_runners = True
        self.max_num_env_runner_restarts = 1000
        self.delay_between_env_runner_restarts_s = 5.0
        self.env_runner_health_probe_timeout_s = 30.0
        # pipelined sampling: a runner whose fragment takes longer than this is killed (and so
        # restarted); None: never. With every runner down this long, training stops with a message.
        self.sample_hang_timeout_s: float | None = 1800.0
        self.all_runners_down_timeout_s = 300.0
        # RLlib syncs the runners' connector states after every iteration by a blocking call to
        # each runner, which waits for the fragment a pipelined runner is sampling (3.6 s per
        # iteration, the learner idle). Our connectors keep no state (no observation filter), so
        # training_step sends the runners only what that sync carried that they use: the global
        # env-step count (their planner-start clock), fire-and-forget (_send_env_steps).
        self._dont_auto_sync_env_runner_states = True
        self.callbacks_class = WMRMoECallbacks
        self.enable_rl_module_and_learner = True
        self.enable_env_runner_and_connector_v2 = True
        self.num_learners = 0
        self.train_batch_size = None

    def training(
        self,
        *,
        preset: str | Any = NotProvided,
        method: dict[str, Any] | Any = NotProvided,
        overlap_sampling: bool | Any = NotProvided,
        save_replay: bool | Any = NotProvided,
        learner_threads: int | Any | None = NotProvided,
        sample_hang_timeout_s: float | Any | None = NotProvided,
        all_runners_down_timeout_s: float | Any = NotProvided,
        **kwargs: Any,
    ) -> WMRMoEConfig:
        """``preset``: debug | cpu | paper; ``method``: nested overrides of :class:`MethodConfig`;
        ``learner_threads``: the learner's torch threads (None: torch's default);
        ``sample_hang_timeout_s``, ``all_runners_down_timeout_s``: pipelined sampling's fault
        handling (``__init__``)."""
        super().training(**kwargs)
        if preset is not NotProvided:
            self.preset = preset
            overrides = {} if method is NotProvided else method
            self.method = MethodConfig.from_preset(preset, overrides).to_dict()
        elif method is not NotProvided:
            base = MethodConfig.from_dict(self.method)
            self.method = base.replace(**method).to_dict() if method else base.to_dict()
        if overlap_sampling is not NotProvided:
            self.overlap_sampling = bool(overlap_sampling)
        if save_replay is not NotProvided:
            self.save_replay = bool(save_replay)
        if learner_threads is not NotProvided:
            self.learner_threads = learner_threads
        if sample_hang_timeout_s is not NotProvided:
            self.sample_hang_timeout_s = sample_hang_timeout_s
        if all_runners_down_timeout_s is not NotProvided:
            self.all_runners_down_timeout_s = float(all_runners_down_timeout_s)
        return self

    @property
    def method_config(self) -> MethodConfig:
        return MethodConfig.from_dict(self.method)

    def validate(self) -> None:
        super().validate()
        try:
            MethodConfig.from_dict(self.method)
        except ConfigError as exc:
            self._value_error(f"WMRMoEConfig.method: {exc}")
        if self.is_multi_agent:
            self._value_error("WM-RMoE is single-agent.")
        if self.num_learners > 1:
            self._value_error("WM-RMoE trains on one learner (num_learners 0 or 1).")
        threads = self.learner_threads
        if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
            self._value_error(
                f"learner_threads={threads!r}: give a whole number of torch threads >= 1, or None for "
                "torch's default."
            )

    def get_default_rl_module_spec(self) -> RLModuleSpec:
        return RLModuleSpec(module_class=WMRMoERLModule, model_config={"method": self.method})

    def get_default_learner_class(self) -> type:
        return WMRMoETorchLearner

    @property
    def _model_config_auto_includes(self) -> dict[str, Any]:
        return super()._model_config_auto_includes | {"method": self.method}

    def build_env_to_module_connector(self, env: Any = None, spaces: Any = None, device: Any = None) -> Any:
        connector = super().build_env_to_module_connector(env=env, spaces=spaces, device=device)
        if self.add_default_connectors_to_env_to_module_pipeline:
            connector.insert_before(AddStatesFromEpisodesToBatch, AddIsFirstsToBatch())
        return connector


class WMRMoE(Algorithm):
    # an iteration that owes at least this many learner updates (the catch-up after the prefill:
    # 2 500 in the cpu preset, minutes on a CPU) reports them in tenths through ``progress``
    CATCH_UP_REPORT = 500

    @classmethod
    def get_default_config(cls) -> WMRMoEConfig:
        return WMRMoEConfig()

    def setup(self, config: AlgorithmConfig) -> None:
        super().setup(config)
        method = MethodConfig.from_dict(self.config.method)
        self.method_cfg = method
        wm = method.world_model
        self.replay = SequenceReplay(
            method.training.replay_capacity,
            obs_dim=wm.obs_dim,
            action_dim=wm.action_dim,
            columns=replay_columns(),
            seed=method.training.seed,
        )
        self.stager = EpisodeStager(self.replay, method.expert.gamma_c)
        self._updates_done = 0
        self._env_steps = 0
        self._busy = {"sample_s": 0.0, "learn_s": 0.0, "wall_s": 0.0, "runner_s": 0.0, "span_s": 0.0}
        self._last_step_end: float | None = None  # pipelined runners sample between iterations too
        self._recent_disc_cost: list[float] = []
        self._sent: dict[Any, tuple[int, float]] = {}  # fragment request -> (runner id, sent at)
        self._restarts = 0  # env runners brought back into service
        self.fragments_from: dict[int, int] = {}  # runner id -> fragments received (pipelined)
        self._runner_pid: dict[int, int] = {}  # runner id -> process id of its last fragment
        self.replay_restored = False  # set_state: the checkpoint held the replay's rows
        # where a long catch-up reports (``wmrmoe train`` prints to stderr unless --quiet)
        self.progress: Callable[[str], None] | None = None

    # -- one iteration -------------------------------------------------------------------
    def training_step(self) -> None:
        t_iter = time.perf_counter()
        cfg = self.method_cfg
        runners = self.env_runner_group.num_remote_env_runners()
        if self.config.overlap_sampling and runners > 0:
            by_runner, sample_s, runner_s = self._collect_ready()
        else:
            t0 = time.perf_counter()
            episodes, runner_metrics = synchronous_parallel_sample(
                worker_set=self.env_runner_group,
                max_env_steps=None,
                sample_timeout_s=self.config.sample_timeout_s,
                _uses_new_env_runners=True,
                _return_metrics=True,
            )
            sample_s = time.perf_counter() - t0
            # sequential: every runner samples within the driver's wait and none outside it, so
            # this is an upper bound of their busy time (the slowest runner sets the wait)
            runner_s = sample_s * max(runners, 1)
            self.metrics.aggregate(runner_metrics, key=ENV_RUNNER_RESULTS)
            by_runner = [(None, episodes)]
        t_ingest = time.perf_counter()
        new_steps = sum(self.stager.add_chunks(eps, source=rid) for rid, eps in by_runner)
        ingest_s = time.perf_counter() - t_ingest  # the driver's cost of taking the fragments in
        self._env_steps += new_steps
        for ep in self.stager.pop_finished():
            self._recent_disc_cost = ([*self._recent_disc_cost, ep["discounted_cost"]])[-100:]

        # Learner updates owed by the training ratio: replayed (B * T) per sampled env step.
        t0 = time.perf_counter()
        B, T = cfg.world_model.batch_size, cfg.world_model.seq_len
        owed = 0
        if self._env_steps >= cfg.training.prefill_steps and self.replay.can_sample(T):
            owed = cfg.training.target_updates(self._env_steps, B * T) - self._updates_done
        timesteps = {
            NUM_ENV_STEPS_SAMPLED_LIFETIME: self._env_steps,
            "episode_discounted_cost_mean": (
                float(np.mean(self._recent_disc_cost)) if self._recent_disc_cost else None
            ),
        }
        report = self.progress if owed >= self.CATCH_UP_REPORT else None
        for i in range(max(owed, 0)):
            batch = self.replay.sample(
                B,
                T,
                cost_fraction=cfg.training.cost_replay_fraction,
                cost_threshold=cfg.training.cost_replay_threshold,
                recent_fraction=cfg.training.recent_replay_fraction,
                recent_steps=cfg.training.recent_replay_steps,
            )
            learner_results = self.learner_group.update(
                batch=SampleBatch(batch).as_multi_agent(), timesteps=timesteps
            )
            self.metrics.aggregate(learner_results, key=LEARNER_RESULTS)
            self._updates_done += 1
            if report is not None and (i + 1) * 10 // owed > i * 10 // owed:  # a tenth done
                rate = (i + 1) / max(time.perf_counter() - t0, 1e-9)
                report(
                    f"learner catch-up: {i + 1}/{owed} updates ({rate:.1f}/s, about "
                    f"{(owed - i - 1) / rate:.0f} s left)"
                )
        learn_s = time.perf_counter() - t0
        sync_s = 0.0  # the driver's cost of the weight sync (the runners apply it between fragments)
        if owed > 0:
            t_sync = time.perf_counter()
            self.env_runner_group.sync_weights(
                from_worker_or_learner_group=self.learner_group, inference_only=True
            )
            sync_s = time.perf_counter() - t_sync
        self._send_env_steps()
        end = time.perf_counter()
        wall = end - t_iter
        # the runners' clock runs from the previous iteration's end (a pipelined runner goes on
        # sampling while results are written between iterations), or from this one's start
        span = end - (t_iter if self._last_step_end is None else self._last_step_end)
        self._last_step_end = end
        self._busy["sample_s"] += sample_s
        self._busy["learn_s"] += learn_s
        self._busy["wall_s"] += wall
        self._busy["runner_s"] += runner_s
        self._busy["span_s"] += span
        self.metrics.log_dict(
            {
                "wmrmoe/env_steps": self._env_steps,
                "wmrmoe/learner_updates": self._updates_done,
                "wmrmoe/runner_restarts": self._restarts,
                "wmrmoe/staged_episodes": self.stager.staged_episodes,
                "wmrmoe/replay_steps": len(self.replay),
                "wmrmoe/replay_bytes_per_step": self.replay.bytes_per_step,
                "wmrmoe/updates_this_iter": max(owed, 0),
                "wmrmoe/sample_s": sample_s,
                "wmrmoe/learn_s": learn_s,
                "wmrmoe/ingest_s": ingest_s,
                "wmrmoe/sync_s": sync_s,
                "wmrmoe/iter_s": wall,
                "wmrmoe/sampling_utilisation": self._busy["sample_s"] / max(self._busy["wall_s"], 1e-9),
                "wmrmoe/learning_utilisation": self._busy["learn_s"] / max(self._busy["wall_s"], 1e-9),
                "wmrmoe/runner_utilisation": self._busy["runner_s"]
                / max(max(runners, 1) * self._busy["span_s"], 1e-9),
                "wmrmoe/lambda": self._learner_lambda(),
            },
            window=1,
        )

    def _send_env_steps(self) -> None:
        """The global env-step count to every remote runner, fire-and-forget: a busy runner takes
        it after its fragment. RLlib keeps one request per runner and tag in flight, so while the
        last count still waits behind a fragment this one is dropped; the next iteration sends a
        newer one. (A restore sets the runners' count itself: RLlib's restore_from_path.)"""
        group = self.env_runner_group
        if group.num_remote_env_runners() == 0:  # the local runner counts every step itself
            return
        group.fetch_ready_async_reqs(tags=STEPS_TAG, timeout_seconds=0.0)  # frees answered slots
        group.foreach_env_runner_async(_env_steps_setter(self._env_steps), tag=STEPS_TAG)

    # -- overlapped sampling -------------------------------------------------------------
    def _collect_ready(self) -> tuple[list[tuple[Any, list[Any]]], float, float]:
        """The fragments that are ready (waiting for at least one); their runners sample on at once.
        Returns ``(runner id, episodes)`` pairs, the seconds waited and the seconds the runners took
        to sample them.

        Idle runners are asked before the wait (:func:`fetch_first_ready`; a restarted runner is
        asked again on the next try) and, those that just returned, after it.
        """
        group = self.env_runner_group
        t0 = time.perf_counter()
        results: list[Any] = []
        down_since: float | None = None
        while not results:
            self._stop_hung_runners(group)
            results = fetch_first_ready(group, _sample_with_metrics, SAMPLE_TAG)
            self._note_requests(group)
            if results or group.num_healthy_remote_env_runners() > 0:
                down_since = None
                continue
            # every runner is down (a lost node?): bring back what Ray restarted, bounded
            if self.restore_env_runners(group):
                continue
            now = time.perf_counter()
            if down_since is None:
                down_since = now
                if self.progress is not None:
                    self.progress(
                        f"all {group.num_remote_env_runners()} env runner(s) are down; waiting up to "
                        f"{self.config.all_runners_down_timeout_s:.0f} s for Ray to restart them"
                    )
            elif now - down_since > self.config.all_runners_down_timeout_s:
                raise RunnersDownError(
                    f"all {group.num_remote_env_runners()} env runner(s) have been down for "
                    f"{now - down_since:.0f} s (a lost node, or a runner that fails at start); training "
                    "stops. Check the cluster (`ray status`) and the runners' logs, then --resume."
                )
        group.foreach_env_runner_async(_sample_with_metrics, tag=SAMPLE_TAG)
        self._note_requests(group)
        sample_s = time.perf_counter() - t0
        by_runner: list[tuple[Any, list[Any]]] = []
        runner_metrics = []
        runner_s = 0.0
        for runner_id, (eps, metrics, seconds, pid) in results:
            before = self._runner_pid.get(runner_id)
            if before is not None and before != pid:  # Ray restarted this runner's process
                self._restarts += 1
                dropped = self.stager.drop_source((runner_id, before))
                if self.progress is not None:
                    self.progress(
                        f"env runner {runner_id} was restarted; {dropped} unfinished episode(s) of it dropped"
                    )
            self._runner_pid[runner_id] = pid
            by_runner.append(((runner_id, pid), eps))
            self.fragments_from[runner_id] = self.fragments_from.get(runner_id, 0) + 1
            runner_metrics.append(metrics)
            runner_s += seconds
        self.metrics.aggregate(runner_metrics, key=ENV_RUNNER_RESULTS)
        return by_runner, sample_s, runner_s

    def _note_requests(self, group: Any) -> None:
        """Remember when each in-flight fragment request was sent (for the hang timeout)."""
        now = time.perf_counter()
        live = in_flight(group, SAMPLE_TAG)
        self._sent = {ref: self._sent.get(ref, (rid, now)) for ref, rid in live.items()}

    def _stop_hung_runners(self, group: Any) -> None:
        """Kill a runner whose fragment has taken longer than ``sample_hang_timeout_s``: its request
        fails, RLlib takes it out of service, Ray restarts its process and the next iteration's
        restore brings it back (its staged episodes dropped, :meth:`restore_env_runners`)."""
        limit = self.config.sample_hang_timeout_s
        if limit is None:
            return
        now = time.perf_counter()
        for ref, (rid, sent) in list(self._sent.items()):
            if now - sent > limit:
                actor = group._worker_manager._actors.get(rid)
                if actor is not None:
                    if self.progress is not None:
                        self.progress(f"env runner {rid}: no fragment for {now - sent:.0f} s; restarting it")
                    ray.kill(actor, no_restart=False)
                del self._sent[ref]

    def restore_env_runners(self, env_runner_group: Any) -> list[int]:
        """RLlib's restore. A restarted runner is recognised by its new process id on its next
        fragment (:meth:`_collect_ready`), which counts the restart and drops the episodes its old
        process had staged: they died with it and never end (none is committed half). That also
        holds where RLlib never saw the runner fail (its last fragment was ready before it died)."""
        return super().restore_env_runners(env_runner_group)

    def _learner_lambda(self) -> float:
        learner = getattr(self.learner_group, "_learner", None)
        if learner is None:  # remote learner: ask it
            return float(self.module_state()["lagrange_lambda"])
        mod = next(iter(learner.module.values())).unwrapped()
        return float(mod.lagrange_lambda)

    # -- checkpoints: replay, counters and RNG besides RLlib's own state -----------------
    def save_to_path(self, path: Any = None, *args: Any, **kwargs: Any) -> str:
        """RLlib's checkpoint plus ``wmrmoe_policy.pt`` (tensors only; what ``wmrmoe eval`` loads)."""
        path = super().save_to_path(path, *args, **kwargs)
        save_policy(
            str(path),
            self.module_state(),
            self.config.method,
            dict(self.config.env_config),
            algo=getattr(self.config, "algo_name", "wmrmoe"),
        )
        return str(path)

    def module_state(self) -> dict[str, Any]:
        """The learner's RLModule state (weights and lambda), wherever the learner runs."""
        state = self.learner_group.get_state(components="learner/rl_module/default_policy")
        return state["learner"]["rl_module"]["default_policy"]

    def get_state(self, *args: Any, **kwargs: Any) -> dict[str, Any]:
        state = super().get_state(*args, **kwargs)
        state["wmrmoe"] = {
            "updates_done": self._updates_done,
            "env_steps": self._env_steps,
            "busy": dict(self._busy),
            "recent_disc_cost": list(self._recent_disc_cost),
            "replay": self.replay.state_dict() if self.config.save_replay else None,
            "replay_rng": copy.deepcopy(self.replay.rng.bit_generator.state),
        }
        return state

    def set_state(self, state: dict[str, Any]) -> None:
        super().set_state(state)
        ours = state.get("wmrmoe")
        if ours:
            self._updates_done = int(ours["updates_done"])
            self._env_steps = int(ours["env_steps"])
            self._busy = {"runner_s": 0.0, "span_s": 0.0, **ours["busy"]}  # older checkpoints lack them
            self._recent_disc_cost = list(ours["recent_disc_cost"])
            self.replay_restored = ours.get("replay") is not None
            if self.replay_restored:
                self.replay.load_state_dict(ours["replay"])
            else:
                self.replay.rng.bit_generator.state = ours["replay_rng"]
