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
