"""What every RLlib baseline algorithm adds for ``wmrmoe train``/``eval`` (a mixin, first in the
bases): the learner's torch threads, the env-step count the training loop reads, the replay in
the checkpoint (RLlib's new-stack checkpoints hold none; its ``store_buffer_in_checkpoints`` is
the old stack's), and ``wmrmoe_policy.pt`` beside each checkpoint."""

from __future__ import annotations

from typing import Any

from ray.rllib.utils.metrics import ENV_RUNNER_RESULTS, NUM_ENV_STEPS_SAMPLED_LIFETIME

from wmrmoe_ray.rllib.policy_file import save_policy


class HarnessAlgorithm:
    """Mixin for an RLlib ``Algorithm`` subclass; its config carries ``baseline`` (the baseline's
    config as a dict), ``algo_name``, ``learner_threads`` and ``save_replay``."""

    config: Any
    metrics: Any
    learner_group: Any

    def setup(self, config: Any) -> None:
        threads = getattr(config, "learner_threads", None)
        if threads and config.num_learners == 0:  # the learner runs in this process
            import torch

            torch.set_num_threads(int(threads))
        super().setup(config)  # type: ignore[misc]
        self.progress = None  # wmrmoe train sets a printer; no baseline has a long phase to report
        self.replay_restored = False  # set_state: the checkpoint held the replay

    @property
    def _env_steps(self) -> int:
        return int(self.metrics.peek((ENV_RUNNER_RESULTS, NUM_ENV_STEPS_SAMPLED_LIFETIME), default=0))

    def replay(self) -> Any:
        """The algorithm's replay buffer (its attribute differs between RLlib's algorithms)."""
        return self.local_replay_buffer  # type: ignore[attr-defined]

    def policy_state(self) -> dict[str, Any]:
        """The tensors ``wmrmoe eval`` needs: by default the learner's whole module."""
        state = self.learner_group.get_state(components="learner/rl_module/default_policy")
        return state["learner"]["rl_module"]["default_policy"]

    def get_state(self, *args: Any, **kwargs: Any) -> dict[str, Any]:
        state = super().get_state(*args, **kwargs)  # type: ignore[misc]
        if getattr(self.config, "save_replay", True) and self.replay() is not None:
            state["wmrmoe_replay"] = self.replay().get_state()
        return state

    def set_state(self, state: dict[str, Any]) -> None:
        super().set_state(state)  # type: ignore[misc]
        self.replay_restored = "wmrmoe_replay" in state
        if self.replay_restored:
            self.replay().set_state(state["wmrmoe_replay"])

    def save_to_path(self, path: Any = None, *args: Any, **kwargs: Any) -> str:
        """RLlib's checkpoint plus ``wmrmoe_policy.pt`` (tensors and plain data only)."""
        path = super().save_to_path(path, *args, **kwargs)  # type: ignore[misc]
        save_policy(
            str(path),
            self.policy_state(),
            dict(self.config.baseline),
            dict(self.config.env_config),
            algo=self.config.algo_name,
        )
        return str(path)
