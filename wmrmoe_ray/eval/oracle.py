"""``oracle-ccem``: GMM-CCEM planning with the true simulator as its model (a diagnostic bound).

The planner (:func:`wmrmoe_ray.core.planner.plan`) reads its model only through the
:class:`~wmrmoe_ray.core.protocols.LatentDynamics` protocol. :class:`OracleDynamics` implements
that protocol over copies of the real env, so the same planner, with the same experts (memory GMM
and IDM-MOBIL; no RL expert, uniform router), plans on exact futures. The gap between this policy
and a trained WM-RMoE checkpoint with the same planner settings is then the part of the gap that
the learned world model causes; what remains against other baselines is the planner's own
(docs/ORACLE.md).

State and features (F = D + 3):

- a state is ``{"slot", "version", "epoch"}`` (long, per row) plus ``"feat"``: the row's env copy in
  the adapter's pool, the number of steps that copy has taken, and the planning call it belongs to;
- ``features(state) = [normalised obs (D), reward, cost, cont]`` of the step that led to the state
  (root: the real observation, 0, 0, 1), so :meth:`~OracleDynamics.predict` and
  :meth:`~OracleDynamics.decode` only slice it; ``cont = 0`` after a collision or road departure;
  a row that terminated stays terminated (later steps: same obs, reward 0, cost 0, cont 0). The
  episode's time limit does not end a row (the learned model's ``cont`` is termination only);
- :meth:`~OracleDynamics.begin` registers the real env(s) as roots (never stepped, never changed);
  the first step of a row from a root copies the root's simulator state into a pooled env
  (:func:`copy_sim_state`: vehicle attributes and arrays, no object graph walk; a deep copy where
  the env holds anything that copy does not know); later steps advance the row's own copy in place.
  A state is linear: each non-root state may be stepped once (the planner's rollouts do exactly
  that); stepping it again raises, and so does a state from an earlier planning call.

Randomness: each pooled copy has a generator of its own (``road.np_random``), never the real env's,
so imagining never advances the real episode's random stream and a copy's draws are one sample of
the future. In this env nothing draws from that generator while stepping (traffic parameters are
drawn at reset; IDM/MOBIL then act deterministically on the state: ``tests/test_oracle.py`` checks
that copies with different generators agree), so the oracle's futures are the true ones given the
ego's actions.

The policy plans on a private *replica* of the harness's env (same config, reset with the same
seed, stepped with the same actions): the harness hands policies observations only, and the env
is deterministic given seed and actions. Every step checks that the replica's observation equals
the harness's bit for bit, so any divergence is an error rather than a silently wrong oracle.
"""

from __future__ import annotations

import copy
import sys
import time
from collections import deque
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from highway_env.road.lane import AbstractLane

from wmrmoe_ray.core.config import MethodConfig
from wmrmoe_ray.core.experts import PlannerMemory
from wmrmoe_ray.core.planner import PlannerConfig, plan
from wmrmoe_ray.core.protocols import Prediction, State
from wmrmoe_ray.core.rule_expert import RuleExpert
from wmrmoe_ray.core.strict_config import ConfigError
from wmrmoe_ray.envs.config import CMDPConfig

PRESET = "cpu"  # the planner settings start from this preset's (core/config.py)
DEFAULT_CANDIDATES = 64  # N: a decision costs about (N I + M) H simulator steps (docs/ORACLE.md)
# what the oracle cannot have: the actor and router read learned latent features, the fused
# kernels exist only for the RSSM
FIXED = {"use_rl_expert": False, "uniform_router": True, "kernel": "reference"}
_FIXED_WHY = {
    "use_rl_expert": "the RL expert's actor reads learned latent features, which the oracle has not",
    "uniform_router": "the router reads learned latent features, which the oracle has not",
    "kernel": "the fused kernels are the RSSM's; any other dynamics steps through the protocol",
}
OPTION_KEYS = ("seed", "planner", "rule", "progress")
PROGRESS_EVERY = 50  # decisions between progress lines (with progress=true)


# -- the simulator-state copy ----------------------------------------------------------------
class _Unsupported(Exception):
    """The env holds something :func:`copy_sim_state` does not know how to copy."""


# What copy_sim_state knows of HighwayCMDPEnv and its road; an env with other attributes is deep-copied.
# taken from the source as they are (plain values, or objects that a step only reads)
_ENV_SHARED = ["time", "steps", "done", "_steps_taken", "_x0", "_density_factor", "_traffic_samples"]
_ENV_SHARED += ["cmdp", "layout", "config", "enable_auto_render"]
# the copy's own (its road, action type, spaces, generator, viewer), or rebuilt from the source
_ENV_OWN = ["road", "action_type", "action_space", "observation_type", "observation_space", "spec"]
_ENV_OWN += ["_np_random", "_np_random_seed", "render_mode", "viewer", "_record_video_wrapper"]
_ENV_OWN += ["_prev_action", "controlled_vehicles"]
_ENV_KEYS = frozenset(_ENV_SHARED + _ENV_OWN)
_ROAD_SHARED = ["network", "record_history", "neighbour_vehicles_connected_lanes", "_geometry_key"]
_ROAD_SHARED += ["_geometry"]
_ROAD_KEYS = frozenset([*_ROAD_SHARED, "vehicles", "objects", "np_random", "_ctx"])
_IMMUTABLE = frozenset({bool, int, float, str, tuple, type(None), np.float64, np.int64, np.bool_})
_CONTROLLED = "_ActionType__controlled_vehicle"  # ActionType's private vehicle (None: env.vehicle)


def _vehicle_dict(vehicle: Any, road: Any) -> dict[str, Any]:
    """A copy of ``vehicle.__dict__`` that shares nothing mutable with it, on ``road``."""
    d = vehicle.__dict__.copy()
    for k, v in d.items():
        t = type(v)
        if t in _IMMUTABLE:
            continue
        if t is np.ndarray:  # position is updated in place (fast.idm.step, Vehicle.step)
            d[k] = v.copy()
        elif t is dict or t is list or t is deque:  # action (changed in place by clip_actions), route, log
            items = v.values() if t is dict else v
            if any(type(x) not in _IMMUTABLE for x in items):
                raise _Unsupported(f"{type(vehicle).__name__}.{k} holds mutable items")
            d[k] = dict(v) if t is dict else list(v) if t is list else deque(v, v.maxlen)
        elif k == "road":
            d[k] = road
        elif not isinstance(v, AbstractLane):  # lanes belong to the (shared, immutable) network
            raise _Unsupported(f"{type(vehicle).__name__}.{k} is a {t.__name__}")
    return d


def copy_sim_state(src: Any, dst: Any) -> None:
    """Make env ``dst`` an exact copy of env ``src``'s simulation, keeping ``dst``'s generator.

    What a step reads and changes: every vehicle's attributes (arrays and containers copied,
    lanes shared with ``src``'s network, which nothing changes), the road's vehicle list, the
    controlled vehicle, the env's clock, step count, previous action and origin. ``dst`` must come
    from :func:`new_copy` (its own action type, road and generator). Raises :class:`_Unsupported`
    where ``src`` holds anything else (the caller then deep-copies).
    """
    if not (src.__dict__.keys() <= _ENV_KEYS and src.road.__dict__.keys() <= _ROAD_KEYS):
        raise _Unsupported("unknown env or road attributes")
    if dst.cmdp is not src.cmdp and dst.cmdp != src.cmdp:
        raise _Unsupported("another env config")  # the action type's ranges come from it
    if src.road.objects:
        raise _Unsupported("road objects")
    rs, rd = src.road, dst.road
    old = rd.vehicles
    vehicles, index = [], {}
    for i, sv in enumerate(rs.vehicles):
        cls = type(sv)
        dv = old[i] if i < len(old) and type(old[i]) is cls else cls.__new__(cls)
        dv.__dict__ = _vehicle_dict(sv, rd)
        vehicles.append(dv)
        index[id(sv)] = dv
    rd.vehicles = vehicles
    rd.objects = []
    for k in _ROAD_SHARED:
        if k in rs.__dict__:
            setattr(rd, k, getattr(rs, k))
    for k in _ENV_SHARED:
        setattr(dst, k, getattr(src, k))
    dst._prev_action = np.array(src._prev_action, copy=True)
    dst.controlled_vehicles = [index[id(v)] for v in src.controlled_vehicles]
    sa, da = src.action_type, dst.action_type
    da.last_action = np.array(sa.last_action, copy=True)
    controlled = getattr(sa, _CONTROLLED, None)
    setattr(da, _CONTROLLED, None if controlled is None else index[id(controlled)])


def new_copy(src: Any, rng: np.random.Generator) -> Any:
    """A deep copy of env ``src`` that shares its road network and draws from ``rng``."""
    net = src.road.network
    memo: dict[int, Any] = {id(net): net}
    for ends in net.graph.values():
        for lanes in ends.values():
            memo.update({id(lane): lane for lane in lanes})
    env = copy.deepcopy(src, memo)
    env._np_random = rng
    env.road.np_random = rng
    return env


# -- the LatentDynamics adapter ----------------------------------------------------------------
class OracleDynamics:
    """:class:`~wmrmoe_ray.core.protocols.LatentDynamics` over exact copies of real envs.

    ``begin(envs, obs)`` starts a planning call (B roots) and returns the root state; the planner
    then expands and steps it (module docstring). Counters for the cost report: ``sim_steps``
    (env steps taken), ``copies`` (root or branch copies) and ``deep_copies`` (of those, deep ones).
    """

    def __init__(self, obs_dim: int, seed: int = 0) -> None:
        self.obs_dim = int(obs_dim)
        self._seed = int(seed)
        self._pool: list[Any] = []  # env copies, reused across planning calls
        self._in_use = 0
        self._envs: list[Any] = []  # node -> env: the roots, then the pool envs in use
        self._version: list[int] = []
        self._done: list[bool] = []
        self._roots = 0
        self._epoch = 0
        self.sim_steps = self.copies = self.deep_copies = 0

    @property
    def feat_dim(self) -> int:
        return self.obs_dim + 3

    # -- planning calls --------------------------------------------------------------------
    def begin(self, envs: Sequence[Any], obs: np.ndarray | torch.Tensor) -> State:
        """Root state ``(B,)`` of real envs ``envs`` whose current observations are ``obs (B, D)``.

        The envs are only read. States of earlier calls become invalid.
        """
        obs = torch.as_tensor(np.asarray(obs, dtype=np.float32)).reshape(len(envs), self.obs_dim)
        self._epoch += 1
        self._in_use = 0
        self._envs = list(envs)
        self._version = [0] * len(envs)
        self._done = [False] * len(envs)
        self._roots = len(envs)
        B = len(envs)
        tail = torch.tensor([0.0, 0.0, 1.0]).expand(B, 3)
        return {
            "slot": torch.arange(B),
            "version": torch.zeros(B, dtype=torch.long),
            "epoch": torch.full((B,), self._epoch, dtype=torch.long),
            "feat": torch.cat([obs, tail], 1),
        }

    def _branch(self, node: int) -> int:
        """A new node whose env is a copy of ``node``'s (the source is not changed)."""
        src = self._envs[node]
        if self._in_use < len(self._pool):
            env = self._pool[self._in_use]
            try:
                copy_sim_state(src, env)
            except _Unsupported:
                env = new_copy(src, env.road.np_random)
                self._pool[self._in_use] = env
                self.deep_copies += 1
        else:
            rng = np.random.default_rng([self._seed, len(self._pool)])
            env = new_copy(src, rng)
            self._pool.append(env)
            self.deep_copies += 1
        self._in_use += 1
        self.copies += 1
        self._envs.append(env)
        self._version.append(0)
        self._done.append(self._done[node])
        return len(self._envs) - 1

    # -- LatentDynamics ----------------------------------------------------------------------
    def img_step(self, state: State, action: torch.Tensor) -> State:
        """One env step per row with ``action (R, A)``; rows that terminated stay terminated."""
        slots = state["slot"].tolist()
        versions = state["version"].tolist()
        if any(e != self._epoch for e in state["epoch"].tolist()):
            raise RuntimeError(
                "oracle: this state belongs to an earlier planning call; call begin() for a new root"
            )
        D = self.obs_dim
        acts = action.detach().to("cpu", torch.float64).numpy()
        feat = state["feat"].detach().to("cpu", torch.float32).numpy().copy()
        out_slot, out_version = list(slots), list(versions)
        owner: set[int] = set()
        moves: list[tuple[int, int, bool]] = []  # (row, node, copy first)
        for r, (s, v) in enumerate(zip(slots, versions, strict=True)):
            if v != self._version[s]:
                raise RuntimeError(
                    "oracle: this state was already stepped (each non-root state may be stepped once)"
                )
            if self._done[s]:
                feat[r, D:] = 0.0  # terminated: reward 0, cost 0, cont 0; obs kept
                continue
            branch = s < self._roots or s in owner  # roots are never stepped; nor shared slots twice
            if not branch:
                owner.add(s)
            moves.append((r, s, branch))
        # copies first, so that a slot advanced in place below is copied in its old state
        nodes = [self._branch(s) if branch else s for _, s, branch in moves]
        for (r, _, _), node in zip(moves, nodes, strict=True):
            obs, reward, terminated, _, info = self._envs[node].step(acts[r])
            self.sim_steps += 1
            self._version[node] += 1
            self._done[node] = bool(terminated)
            out_slot[r], out_version[r] = node, self._version[node]
            feat[r, :D] = obs
            feat[r, D:] = (reward, info["cost"], 0.0 if terminated else 1.0)
        return {
            "slot": torch.tensor(out_slot, dtype=torch.long),
            "version": torch.tensor(out_version, dtype=torch.long),
            "epoch": state["epoch"].clone(),
            "feat": torch.from_numpy(feat).to(state["feat"].dtype),
        }

    def features(self, state: State) -> torch.Tensor:
        return state["feat"]

    def predict(self, feat: torch.Tensor) -> Prediction:
        D = self.obs_dim
        return Prediction(reward=feat[..., D], cost=feat[..., D + 1], cont=feat[..., D + 2])

    def decode(self, feat: torch.Tensor) -> torch.Tensor:
        return feat[..., : self.obs_dim]


# -- configuration -------------------------------------------------------------------------------
def oracle_config(options: Mapping[str, Any] | None = None) -> tuple[MethodConfig, int, bool]:
    """``(method config, seed, progress)`` from the policy options, validated strictly.

    Options: ``seed`` (int), ``progress`` (bool), ``planner.<key>`` and ``rule.<key>`` (any key of
    :class:`PlannerConfig` / ``RuleExpertConfig``). Planner defaults: the ``cpu`` preset's, with
    ``candidates = 64`` and, unless ``planner.elites`` is given, the preset's elite fraction E / N
    (at least M). ``use_rl_expert``, ``uniform_router`` and ``kernel`` are fixed (:data:`FIXED`).
    """
    opts = dict(options or {})
    unknown = sorted(set(opts) - set(OPTION_KEYS))
    sections = {k: opts.get(k, {}) for k in ("planner", "rule")}
    flat = [k for k, v in sections.items() if not isinstance(v, Mapping)]
    if unknown or flat:
        raise ConfigError(
            f"policy 'oracle-ccem': unknown option(s) {unknown or flat}; it takes 'seed', 'progress', "
            "'planner.<key>' and 'rule.<key>' (e.g. planner.candidates=64, planner.horizon=15)."
        )
    seed, progress = opts.get("seed", 0), opts.get("progress", True)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"policy 'oracle-ccem': seed must be an integer >= 0, got {seed!r}.")
    if not isinstance(progress, bool):
        raise ConfigError(f"policy 'oracle-ccem': progress must be true or false, got {progress!r}.")
    planner = dict(sections["planner"])
    for key, value in FIXED.items():
        if key in planner and planner[key] != value:
            raise ConfigError(
                f"planner.{key}={planner[key]!r} is not available to oracle-ccem: {_FIXED_WHY[key]}; "
                f"leave it at {value!r}."
            )
    if planner.get("terminal_value"):
        raise ConfigError("planner.terminal_value needs a learned critic, which oracle-ccem has not.")
    preset = MethodConfig.from_preset(PRESET).planner
    candidates = planner.get("candidates", DEFAULT_CANDIDATES)
    components = planner.get("components", preset.components)
    if "elites" not in planner and all(type(v) is int for v in (candidates, components)):
        fraction = preset.elites / preset.candidates
        planner["elites"] = min(candidates, max(round(fraction * candidates), components))
    planner = {"candidates": DEFAULT_CANDIDATES, **planner, **FIXED}
    method = MethodConfig.from_preset(PRESET, {"planner": planner, "rule": dict(sections["rule"])})
    return method, int(seed), progress


def decision_sim_steps(cfg: PlannerConfig) -> int:
    """Simulator steps one decision takes at most: ``(N I + M) H`` (no row terminates early)."""
    return (cfg.candidates * cfg.iterations + cfg.n_components) * cfg.horizon


# -- the policy ------------------------------------------------------------------------------------
class OracleCCEMPolicy:
    """GMM-CCEM on the true simulator as a single-env evaluation policy (module docstring).

    Per step: plan on the replica (root) with the planner memory of the previous decision (reset at
    episode start, as :class:`~wmrmoe_ray.core.agent.Agent` does), execute ``plan(...).action``,
    step the replica with it. ``episode_stats``: mean feasible fraction, fallback share, the
    executed plan's H-step cost (exact: the traffic is deterministic given the ego's actions), and
    the cost of a decision (simulator steps, copies, seconds).
    """

    def __init__(self, env_cfg: CMDPConfig, options: dict[str, Any]) -> None:
        self.method, self._base_seed, self.progress = oracle_config(options)
        self.cfg: PlannerConfig = self.method.planner
        self.env_cfg = env_cfg
        self.rule = RuleExpert(env_cfg.layout(), self.method.rule)
        self.dynamics = OracleDynamics(env_cfg.layout().obs_dim, seed=self._base_seed)
        self._replica: Any = None  # built at the first reset (the driver only validates options)
        self._obs = np.zeros(0, dtype=np.float32)
        self._seed = 0
        self._gen = torch.Generator().manual_seed(self._base_seed)
        self._memory: PlannerMemory | None = None
        self._prev_action = torch.zeros(1, self.cfg.action_dim)
        self._stats: dict[str, float] = {}
        self._t0 = time.perf_counter()

    def reset(self, *, seed: int, info: dict[str, Any]) -> None:
        if self._replica is None:
            from wmrmoe_ray.envs.highway_cmdp import HighwayCMDPEnv

            self._replica = HighwayCMDPEnv(self.env_cfg)
        self._obs, own = self._replica.reset(seed=seed)
        if info and own.get("density_factor") != info.get("density_factor"):
            raise RuntimeError(
                "oracle-ccem: its replica of the env started another episode than the harness's "
                f"(density factor {own.get('density_factor')} vs {info.get('density_factor')}); "
                "the policy must be built with the env's own config."
            )
        self._seed = int(seed)
        self._gen = torch.Generator().manual_seed(self._base_seed * 1_000_003 + int(seed))
        cfg = self.cfg
        self._memory = PlannerMemory.initial(1, cfg.horizon, cfg.action_dim, cfg.n_components, cfg.init_std)
        self._prev_action = torch.zeros(1, cfg.action_dim)  # the env's previous action at reset
        self._stats = dict.fromkeys(
            ("decisions", "feasible_frac", "fallback", "plan_cost", "sim_steps", "copies", "seconds"), 0.0
        )
        self._t0 = time.perf_counter()
        if self.progress:
            print(
                f"oracle-ccem: episode seed {seed}: N={cfg.candidates} H={cfg.horizon} "
                f"I={cfg.iterations} M={cfg.n_components}, up to {decision_sim_steps(cfg)} simulator "
                "steps per decision",
                file=sys.stderr,
                flush=True,
            )

    def act(self, obs: np.ndarray) -> np.ndarray:
        if self._replica is None:
            raise RuntimeError("oracle-ccem: call reset() before act()")
        obs = np.asarray(obs, dtype=np.float32)
        if not np.array_equal(obs, self._obs):
            raise RuntimeError(
                "oracle-ccem: the observation differs from its replica's: the env was stepped with "
                "other actions than this policy's, or is not the config the policy was built with."
            )
        dyn = self.dynamics
        t0, steps0, copies0 = time.perf_counter(), dyn.sim_steps, dyn.copies
        obs_t = torch.from_numpy(obs)[None]
        root = dyn.begin([self._replica], obs_t)
        result = plan(
            dyn,
            root,
            obs_t,
            self.cfg,
            generator=self._gen,
            rule=self.rule if self.cfg.use_rule_expert else None,
            memory=self._memory,
            prev_action=self._prev_action,
        )
        self._memory, self._prev_action = result.memory, result.action
        action = result.action[0].numpy().astype(np.float64)
        self._obs, *_ = self._replica.step(action)
        tr, s = result.trace, self._stats
        s["decisions"] += 1
        s["feasible_frac"] += float(tr.feasible_count[0]) / self.cfg.candidates
        s["fallback"] += float(tr.fallback[0])
        s["plan_cost"] += float(tr.plan_cost[0])
        s["sim_steps"] += dyn.sim_steps - steps0
        s["copies"] += dyn.copies - copies0
        s["seconds"] += time.perf_counter() - t0
        if self.progress and s["decisions"] % PROGRESS_EVERY == 0:
            print(
                f"oracle-ccem: episode seed {self._seed}: {int(s['decisions'])} decisions, "
                f"{s['seconds'] / s['decisions']:.2f} s each",
                file=sys.stderr,
                flush=True,
            )
        return action

    def episode_stats(self) -> dict[str, float]:
        s = self._stats
        n = s.get("decisions", 0.0)
        if not n:
            return {}
        out = {
            "feasible_frac": s["feasible_frac"] / n,
            "fallback": s["fallback"] / n,
            "plan_cost": s["plan_cost"] / n,
            "sim_steps_per_decision": s["sim_steps"] / n,
            "copies_per_decision": s["copies"] / n,
            "decision_s": s["seconds"] / n,
        }
        if self.progress:
            print(
                f"oracle-ccem: episode seed {self._seed} done: {int(n)} decisions in "
                f"{time.perf_counter() - self._t0:.1f} s, {out['decision_s']:.2f} s and "
                f"{out['sim_steps_per_decision']:.0f} simulator steps per decision, feasible "
                f"{out['feasible_frac']:.2f}, fallback {out['fallback']:.2f}",
                file=sys.stderr,
                flush=True,
            )
        return out
