"""Side-by-side replay of ``stock`` and ``fast``: the identity check behind the tests and the benchmark.

Both simulators are reset with the same seed and fed the same actions (chosen from the stock
observation); after the reset and after every step the two are compared *bit for bit*:
observation, reward, terminated, truncated, every info value (reset infos too, except
``simulator``), and every vehicle's state (position, heading, speed, lane and target lane, crashed,
impact, IDM timer, action). Comparison is by type and exact bits (``float.hex``, raw array bytes),
so ``-0.0 != 0.0`` here. Episodes run the full ``steps`` even past termination, so crashed and
off-road egos keep being exercised.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

POLICIES = ("random", "wander", "rule")
"""``random``: uniform in [-1, 1]^2; ``wander``: uniform acceleration, steering x0.1 (stays among
traffic); ``rule``: the IDM-MOBIL rule expert (:class:`wmrmoe_ray.core.rule_expert.RuleExpert`)."""

_VEHICLE_FIELDS = ("position", "heading", "speed", "lane_index", "target_lane_index", "crashed", "impact")


@dataclass
class EpisodeReport:
    density: str
    seed: int
    policy: str
    steps: int = 0  # steps compared
    terminated_at: int | None = None  # first step with terminated or truncated
    mismatches: list[str] = field(default_factory=list)  # first few, "step N: path: stock != fast"
    max_abs_diff: float = 0.0  # over every numeric leaf compared

    @property
    def identical(self) -> bool:
        return not self.mismatches


def compare_episode(
    density: str, seed: int, policy: str, steps: int = 200, **overrides: Any
) -> EpisodeReport:
    """Replay one episode on both simulators and report every difference."""
    from wmrmoe_ray.envs.highway_cmdp import HighwayCMDPEnv

    if policy not in POLICIES:
        raise ValueError(f"policy={policy!r} is unknown; choose one of {POLICIES}")
    stock = HighwayCMDPEnv(density=density, simulator="stock", **overrides)
    fast = HighwayCMDPEnv(density=density, simulator="fast", **overrides)
    report = EpisodeReport(density=density, seed=seed, policy=policy)
    act = _policy(policy, stock, seed)

    obs_s, info_s = stock.reset(seed=seed)
    obs_f, info_f = fast.reset(seed=seed)
    if (info_s.pop("simulator"), info_f.pop("simulator")) != ("stock", "fast"):
        report.mismatches.append("reset: info['simulator'] is not the simulator's name")
    _check(report, "reset", (obs_s, info_s, _vehicles(stock)), (obs_f, info_f, _vehicles(fast)))
    for t in range(steps):
        action = act(obs_s)
        out_s, out_f = stock.step(action), fast.step(action)
        report.steps = t + 1
        _check(report, f"step {t}", (*out_s, _vehicles(stock)), (*out_f, _vehicles(fast)))
        if report.terminated_at is None and (out_s[2] or out_s[3]):
            report.terminated_at = t
        if len(report.mismatches) >= 5:
            break
        obs_s = out_s[0]
    return report


def _policy(name: str, env, seed: int):
    rng = np.random.default_rng(seed + 7919)
    if name == "random":
        return lambda obs: rng.uniform(-1.0, 1.0, size=2)
    if name == "wander":
        return lambda obs: rng.uniform(-1.0, 1.0, size=2) * np.array([1.0, 0.1])
    import torch

    from wmrmoe_ray.core.rule_expert import RuleExpert

    expert = RuleExpert(env.layout)

    def rule(obs):
        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # one tiny batch: threading only costs (20 ms vs 3 ms per call here)
        try:
            with torch.no_grad():
                return expert(torch.as_tensor(obs)).numpy().astype(np.float64)
        finally:
            torch.set_num_threads(threads)

    return rule


def _vehicles(env) -> list[dict[str, Any]]:
    out = []
    for v in env.road.vehicles:
        state = {name: getattr(v, name, None) for name in _VEHICLE_FIELDS}
        state["class"] = type(v).__name__
        state["timer"] = getattr(v, "timer", None)
        state["action"] = dict(v.action)
        out.append(state)
    return out


def _key(x: Any) -> Any:
    """A hashable value equal for two objects iff they match in type, structure and exact bits."""
    t = type(x)
    if t is float or isinstance(x, np.floating):
        return t, float(x).hex()
    if t is tuple or t is list:
        return t, tuple(_key(e) for e in x)
    if t is dict:
        return t, tuple((k, _key(v)) for k, v in x.items())
    if t is np.ndarray:
        return t, x.dtype.str, x.shape, x.tobytes()
    return t, x


def _check(report: EpisodeReport, where: str, a: Any, b: Any) -> None:
    if _key(a) == _key(b):  # fast path; _diff below gives the same verdict, with paths
        return
    found = False
    for path, x, y in _diff(a, b, ""):
        found = True
        if len(report.mismatches) < 5:
            report.mismatches.append(f"{where}: {path or '.'}: {x!r} != {y!r}")
    if found:  # bit-identical leaves differ by exactly 0
        report.max_abs_diff = max(report.max_abs_diff, _max_abs(a, b))


def _diff(a: Any, b: Any, path: str):
    """Yield ``(path, a, b)`` wherever ``a`` and ``b`` differ in type, structure or exact bits."""
    if type(a) is not type(b):
        yield path, a, b
    elif isinstance(a, dict):
        if list(a) != list(b):
            yield path + "<keys>", list(a), list(b)
        else:
            for k in a:
                yield from _diff(a[k], b[k], f"{path}[{k!r}]")
    elif isinstance(a, list | tuple):
        if len(a) != len(b):
            yield path + "<len>", len(a), len(b)
        else:
            for i, (x, y) in enumerate(zip(a, b, strict=True)):
                yield from _diff(x, y, f"{path}[{i}]")
    elif isinstance(a, np.ndarray):
        if a.dtype != b.dtype or a.shape != b.shape or a.tobytes() != b.tobytes():
            yield path, a, b
    elif isinstance(a, float | np.floating):
        if float(a).hex() != float(b).hex():
            yield path, a, b
    elif a != b:
        yield path, a, b


def _max_abs(a: Any, b: Any) -> float:
    """Largest ``|a - b|`` over the numeric leaves of two same-shaped structures (inf if unlike)."""
    if isinstance(a, dict) and isinstance(b, dict) and list(a) == list(b):
        return max((_max_abs(a[k], b[k]) for k in a), default=0.0)
    if isinstance(a, list | tuple) and isinstance(b, list | tuple) and len(a) == len(b):
        return max((_max_abs(x, y) for x, y in zip(a, b, strict=True)), default=0.0)
    if isinstance(a, bool | np.bool_ | str) or a is None or b is None:
        return 0.0 if a == b else float("inf")
    try:
        x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    except (TypeError, ValueError):
        return 0.0 if a == b else float("inf")
    if x.shape != y.shape:
        return float("inf")
    if x.size == 0:
        return 0.0
    with np.errstate(invalid="ignore"):
        d = np.abs(x - y)
    same_nan = np.isnan(x) & np.isnan(y)
    return float(np.max(np.where(same_nan, 0.0, d)))
