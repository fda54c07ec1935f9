"""The call signatures the docs write out match the code's (inspect.signature)."""

import inspect
import pathlib
import re

import pytest

from wmrmoe_ray.core.config import MethodConfig, build_parts
from wmrmoe_ray.core.experts import PlannerMemory
from wmrmoe_ray.core.planner import plan
from wmrmoe_ray.core.router import Router, split_budget, summarize_memory

DOCS = pathlib.Path(__file__).resolve().parents[1] / "docs"

# (doc, the name as written there, the callable)
DOCUMENTED = [
    ("PLANNER.md", "plan", plan),
    ("PLANNER.md", "PlannerMemory", PlannerMemory),
    ("PLANNER.md", "Router", Router),
    ("PLANNER.md", "forward", Router.forward),
    ("PLANNER.md", "summarize_memory", summarize_memory),
    ("PLANNER.md", "split_budget", split_budget),
    ("PLANNER.md", "build_parts", build_parts),
    ("PLANNER.md", "from_preset", MethodConfig.from_preset),
]


def documented_params(text: str, name: str) -> list[tuple[str, str | None]]:
    """``[(name, default or None)]`` of the first ``` `name(...)` ``` in ``text`` ('*' kept)."""
    m = re.search(r"`" + re.escape(name) + r"\(([^`]*)\)", text)
    assert m, f"no `{name}(...)` written"
    out = []
    for token in (t.strip() for t in m.group(1).split(",")):
        if not token:
            continue
        key, eq, default = token.partition("=")
        out.append((key.strip(), default.strip() if eq else None))
    return out


def check(text: str, doc: str, name: str, func) -> None:
    params = [p for p in inspect.signature(func).parameters.values() if p.name != "self"]
    written = documented_params(text, name)
    names = [k for k, _ in written if k != "*"]
    assert names == [p.name for p in params[: len(names)]], f"docs/{doc}: {name}({', '.join(names)})"
    missing = [p.name for p in params[len(names) :] if p.default is inspect.Parameter.empty]
    assert not missing, f"docs/{doc}: {name}(...) leaves out required {missing}"
    by_name = {p.name: p for p in params}
    for key, default in written:
        if key != "*" and default is not None:
            assert default == repr(by_name[key].default), f"docs/{doc}: {name}: {key}={default}"
    if "*" in [k for k, _ in written]:
        star = [k for k, _ in written].index("*")
        assert all(p.kind is inspect.Parameter.KEYWORD_ONLY for p in params[star : len(names)])


@pytest.mark.parametrize(("doc", "name", "func"), DOCUMENTED, ids=[d[1] for d in DOCUMENTED])
def test_a_documented_signature_matches_the_code(doc, name, func):
    check((DOCS / doc).read_text(), doc, name, func)


def test_the_check_catches_a_drifted_signature():
    drifted = "`plan(dynamics, state, obs, cfg, *, generator, actor=None, rule=None, router=None)`"
    check(
        drifted,
        "X.md",
        "plan",
        lambda dynamics, state, obs, cfg, *, generator, actor=None, rule=None, router=None: 0,
    )
    with pytest.raises(AssertionError, match="required"):  # a parameter without default left out
        check(
            drifted,
            "X.md",
            "plan",
            lambda dynamics, state, obs, cfg, *, generator, actor=None, rule=None, router=None, extra: 0,
        )
    with pytest.raises(AssertionError, match="router"):  # a renamed parameter
        check(
            drifted,
            "X.md",
            "plan",
            lambda dynamics, state, obs, cfg, *, generator, actor=None, rule=None, gate=None: 0,
        )
    with pytest.raises(AssertionError, match="actor=None"):  # a changed default
        check(
            drifted,
            "X.md",
            "plan",
            lambda dynamics, state, obs, cfg, *, generator, actor=1, rule=None, router=None: 0,
        )
