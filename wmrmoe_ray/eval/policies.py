"""Policies the harness can evaluate, behind one small interface.

A policy is named by a *spec* string: a registered name (``idm-mobil``, ``random``) or, once
training exists, a checkpoint path. Specs are resolved and validated in the driver before Ray
starts (:func:`resolve`), then built inside each worker (:meth:`PolicySpec.build`), so nothing
heavy crosses process boundaries and every later policy (trained WM-RMoE, baselines) plugs in by
registering a builder with :func:`register_builder` or :func:`register_checkpoint_loader`.
"""

from __future__ import annotations

import difflib
import functools
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from wmrmoe_ray.envs.config import CMDPConfig


class Policy(Protocol):
    """What the harness calls. ``act`` takes the normalised observation, returns ``[a, delta]``."""

    def reset(self, *, seed: int, info: dict[str, Any]) -> None: ...

    def act(self, obs: np.ndarray) -> np.ndarray: ...

    def episode_stats(self) -> dict[str, float]:
        """Extra per-episode figures for the record (e.g. mean router weights); may be empty."""
        ...


class BatchPolicy(Protocol):
    """A policy that acts for a group of episodes at once (one batched call per step).

    ``reset`` starts ``len(seeds)`` episodes; ``act(obs (K, D), live (K,) bool)`` returns
    ``(K, 2)`` actions (rows of finished episodes are ignored); ``episode_stats(i)`` is episode
    ``i``'s extra figures.
    """

    def reset(self, *, seeds: list[int], infos: list[dict[str, Any]]) -> None: ...

    def act(self, obs: np.ndarray, live: np.ndarray) -> np.ndarray: ...

    def episode_stats(self, index: int) -> dict[str, float]: ...


@dataclass(frozen=True)
class PolicySpec:
    """A resolved, picklable policy description."""

    name: str  # registry name, or "checkpoint"
    path: str | None = None  # checkpoint path when name == "checkpoint"
    options: dict[str, Any] = field(default_factory=dict)
    # the checkpoint's policy file, carried to remote actors (with_payload): they need no shared disk
    payload: bytes | None = field(default=None, repr=False, compare=False)

    def with_payload(self) -> PolicySpec:
        """This spec with its checkpoint's policy file read into it (in the driver; other policies
        are returned as they are)."""
        if self.name != "checkpoint" or self.payload is not None:
            return self
        from wmrmoe_ray.rllib.policy_file import read_policy_bytes, resolve_checkpoint_dir

        data = read_policy_bytes(resolve_checkpoint_dir(self.path or ""))
        return PolicySpec(name=self.name, path=self.path, options=self.options, payload=data)

    def _preload(self) -> None:
        if self.payload is not None:
            from wmrmoe_ray.rllib.policy_file import preload

            preload(self.path or "", self.payload)

    @property
    def label(self) -> str:
        if self.path is None:
            return self.name
        path = os.path.normpath(self.path)
        if os.path.basename(path) == "checkpoint":  # <run dir>/checkpoint: name it by the run
            path = os.path.dirname(path)
        layer = (self.options.get("safety") or {}).get("layer")
        suffix = {"rule": "+rule-safety-layer", "off": "+no-safety-layer"}.get(str(layer), "")
        if self.options.get("act") == "actor":  # the actor alone (safedreamer: BSRP-Lag)
            suffix += "+actor"
        return f"{_checkpoint_algo_label(self.path)}:{os.path.basename(path)}{suffix}"

    def build(self, env_cfg: CMDPConfig) -> Policy:
        self._preload()
        if self.name == "checkpoint":
            loader = _resolve_loader(self.path or "")
            return loader(self.path or "", env_cfg, self.options)
        return _BUILDERS[self.name](env_cfg, self.options)

    def build_batch(self, env_cfg: CMDPConfig) -> BatchPolicy | None:
        """The batched form of this policy, or None if it has none (it then runs episode by episode)."""
        if self.name != "checkpoint":
            return None
        self._preload()
        batch_loader = _resolve_batch_loader(self.path or "")
        return None if batch_loader is None else batch_loader(self.path or "", env_cfg, dict(self.options))

    @property
    def batches(self) -> bool:
        """Whether :meth:`build_batch` gives a batched policy."""
        self._preload()
        return self.name == "checkpoint" and _resolve_batch_loader(self.path or "") is not None


@functools.lru_cache(maxsize=64)
def _checkpoint_algo_label(path: str) -> str:
    """``wm-rmoe`` for the method's checkpoints, the algo's name for a baseline's (``sac``)."""
    from wmrmoe_ray.rllib.policy_file import checkpoint_payload, payload_algo

    payload = checkpoint_payload(path)
    algo = "wmrmoe" if payload is None else payload_algo(payload)
    return "wm-rmoe" if algo == "wmrmoe" else algo


Builder = Callable[[CMDPConfig, dict[str, Any]], Policy]
CheckpointLoader = Callable[[str, CMDPConfig, dict[str, Any]], Policy]
BatchLoader = Callable[[str, CMDPConfig, dict[str, Any]], BatchPolicy]
_BUILDERS: dict[str, Builder] = {}
_LOADERS: list[tuple[Callable[[str], bool], CheckpointLoader, BatchLoader | None]] = []


def register_builder(name: str, builder: Builder) -> None:
    _BUILDERS[name] = builder


def register_checkpoint_loader(
    matches: Callable[[str], bool], loader: CheckpointLoader, batch_loader: BatchLoader | None = None
) -> None:
    """Register a loader for checkpoint directories that ``matches(path)`` recognises.

    ``batch_loader``, if given, builds the batched form (:class:`BatchPolicy`) of the same policy.
    """
    _LOADERS.append((matches, loader, batch_loader))


def _resolve_batch_loader(path: str) -> BatchLoader | None:
    _ensure_loaders()
    for matches, _, batch_loader in _LOADERS:
        if matches(path):
            return batch_loader
    return None


def _resolve_loader(path: str) -> CheckpointLoader:
    _ensure_loaders()
    for matches, loader, _ in _LOADERS:
        if matches(path):
            return loader
    raise ValueError(
        f"{path!r} is not a checkpoint this version can load (no loader recognises it); "
        "pass a checkpoint directory written by `wmrmoe train`, or a policy name: "
        f"{', '.join(sorted(_BUILDERS))}."
    )


def resolve(spec: str) -> PolicySpec:
    """Validate a policy spec string in the driver; raise ValueError naming the fix."""
    _ensure_loaders()
    if spec in _BUILDERS:
        return PolicySpec(name=spec)
    if os.sep in spec or spec.startswith(".") or os.path.exists(spec):
        path = os.path.abspath(spec)
        if not os.path.exists(path):
            raise ValueError(f"checkpoint {spec!r} does not exist; check the path.")
        _resolve_loader(path)
        return PolicySpec(name="checkpoint", path=path)
    near = difflib.get_close_matches(spec, list(_BUILDERS), n=1)
    hint = f" Did you mean {near[0]!r}?" if near else ""
    raise ValueError(
        f"unknown policy {spec!r}.{hint} Known policies: {', '.join(sorted(_BUILDERS))}, "
        "or a checkpoint directory."
    )


def _ensure_loaders() -> None:
    """Import the modules that register checkpoint loaders (they live in higher layers)."""
    for module in _LOADER_MODULES:
        __import__(module)


_LOADER_MODULES: list[str] = ["wmrmoe_ray.eval.checkpoint_policy", "wmrmoe_ray.baselines.policy"]


# -- built-in policies ------------------------------------------------------------------------
class RulePolicy:
    """The IDM-MOBIL rule expert (core) as a single-env policy."""

    def __init__(self, env_cfg: CMDPConfig, options: dict[str, Any]) -> None:
        import torch

        from wmrmoe_ray.core.rule_expert import RuleExpert, RuleExpertConfig
        from wmrmoe_ray.core.strict_config import from_mapping

        self._torch = torch
        self.expert = RuleExpert(env_cfg.layout(), from_mapping(RuleExpertConfig, options))

    def reset(self, *, seed: int, info: dict[str, Any]) -> None:
        pass

    def act(self, obs: np.ndarray) -> np.ndarray:
        with self._torch.no_grad():
            return self.expert(self._torch.as_tensor(obs)).numpy().astype(np.float64)

    def episode_stats(self) -> dict[str, float]:
        return {}


class RandomPolicy:
    """Uniform actions in [-1, 1]^2, seeded by the episode seed (a lower reference)."""

    def __init__(self, env_cfg: CMDPConfig, options: dict[str, Any]) -> None:
        if options:
            raise ValueError(f"policy 'random' takes no options, got {sorted(options)}")
        self._rng = np.random.default_rng(0)

    def reset(self, *, seed: int, info: dict[str, Any]) -> None:
        self._rng = np.random.default_rng(seed)

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self._rng.uniform(-1.0, 1.0, size=2)

    def episode_stats(self) -> dict[str, float]:
        return {}


register_builder("idm-mobil", RulePolicy)
register_builder("random", RandomPolicy)


def _oracle_ccem(env_cfg: CMDPConfig, options: dict[str, Any]) -> Policy:
    """GMM-CCEM planning on the true simulator (a diagnostic bound; eval/oracle.py, docs/ORACLE.md)."""
    from wmrmoe_ray.eval.oracle import OracleCCEMPolicy

    return OracleCCEMPolicy(env_cfg, options)


register_builder("oracle-ccem", _oracle_ccem)
