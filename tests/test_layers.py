import ast
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1] / "wmrmoe_ray"


def test_importing_core_loads_no_ray():
    code = (
        "import sys, importlib, pkgutil, wmrmoe_ray.core as c\n"
        "for m in pkgutil.walk_packages(c.__path__, 'wmrmoe_ray.core.'):\n"
        "    importlib.import_module(m.name)\n"
        "bad = sorted(m for m in sys.modules if m == 'ray' or m.startswith('ray.'))\n"
        "print(bad); sys.exit(1 if bad else 0)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_importing_the_package_and_envs_loads_no_ray():
    code = (
        "import sys, wmrmoe_ray, wmrmoe_ray.envs.highway_cmdp, wmrmoe_ray.eval.policies\n"
        "sys.exit(1 if 'ray' in sys.modules else 0)\n"
    )
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def _imports(path):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            yield node.module


def test_layers_import_only_downward():
    allowed = {
        "core": {"core"},
        "envs": {"core", "envs"},
    }
    for layer, ok in allowed.items():
        for path in (ROOT / layer).rglob("*.py"):
            for mod in _imports(path):
                if mod == "ray" or mod.startswith("ray."):
                    raise AssertionError(f"{path} imports {mod}")
                if mod.startswith("wmrmoe_ray."):
                    sub = mod.split(".")[1]
                    assert sub in ok, f"{path} (layer {layer}) imports {mod}"


def _module_graph():
    """``{module: modules of wmrmoe_ray it imports}``, function-level imports included; ``from
    pkg import sub`` is an edge to ``pkg.sub`` when that is a module, else to ``pkg``."""
    mods = {}
    for path in ROOT.rglob("*.py"):
        parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods[".".join(parts)] = path

    def owner(name):
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph = {}
    for mod, path in mods.items():
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [
                    f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in mods else node.module
                    for a in node.names
                ]
            else:
                continue
            deps |= {o for n in names if n.startswith("wmrmoe_ray") and (o := owner(n)) not in (None, mod)}
        graph[mod] = deps
    return graph


def _a_cycle(graph):
    """One import circle as a list of modules, or None."""
    state, stack = {}, []

    def visit(v):
        state[v] = "open"
        stack.append(v)
        for w in sorted(graph[v]):
            if state.get(w) == "open":
                return [*stack[stack.index(w) :], w]
            if w not in state and (found := visit(w)):
                return found
        state[v] = "done"
        stack.pop()
        return None

    for v in sorted(graph):
        if v not in state and (found := visit(v)):
            return found
    return None


def test_the_import_graph_has_no_circle():
    graph = _module_graph()
    assert "wmrmoe_ray.cli.main" in graph and "wmrmoe_ray.training" in graph
    cycle = _a_cycle(graph)
    assert cycle is None, " -> ".join(cycle)
    # no command module imports the entry point
    importers = sorted(m for m, deps in graph.items() if "wmrmoe_ray.cli.main" in deps)
    assert importers == ["wmrmoe_ray.__main__", "wmrmoe_ray.cli.__main__"], importers


def test_the_cycle_finder_finds_a_circle():
    assert _a_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _a_cycle({"a": {"b"}, "b": set()}) is None


def test_long_functions_in_core_say_why_in_their_docstring():
    """No function of core/ over 60 lines without a reason ("60 lines") in its docstring."""
    long = []
    for path in (ROOT / "core").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                lines = node.end_lineno - node.lineno + 1
                if lines > 60 and "60 lines" not in (ast.get_docstring(node) or ""):
                    long.append(f"{path.name}:{node.lineno} {node.name} ({lines} lines)")
    assert not long, long
