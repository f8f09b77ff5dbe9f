"""ruff, as declared in the test extras and configured in pyproject.toml, passes on the repository."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("args", [["check", "."], ["format", "--check", "."]], ids=["check", "format"])
def test_ruff(args):
    ruff = shutil.which("ruff") or shutil.which("ruff", path=str(Path(sys.executable).parent))
    assert ruff, "ruff is part of the test extras: pip install -e '.[test]'"
    res = subprocess.run([ruff, *args], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, (res.stdout + res.stderr)[-3000:]


# dsude_jax's layers, lowest first: a module imports only from its own layer or below (the
# package root re-exports the layers up to studies).
LAYERS = {
    "validation": 0, "phases": 0, "model": 1, "sim": 2, "flightlog": 2, "runtime": 3, "studies": 3,
    "": 3.5, "airframe": 4, "tune": 5, "cli": 6,
}  # fmt: skip
MAX_FUNCTION_LINES = 60


def _modules():
    import ast

    for path in sorted((ROOT / "dsude_jax").rglob("*.py")):
        parts = list(path.relative_to(ROOT / "dsude_jax").with_suffix("").parts)
        yield parts, ast.parse(path.read_text())


def _layer(parts: list) -> float:
    return LAYERS.get(parts[0] if parts and parts[0] != "__init__" else "", LAYERS[""])


def _imported(parts: list, node) -> list[list]:
    """The dsude_jax modules (as parts) an import statement names."""
    import ast

    if isinstance(node, ast.Import):
        return [a.name.split(".")[1:] for a in node.names if a.name.startswith("dsude_jax.")]
    if node.level:
        base = parts[: len(parts) - node.level]
    elif node.module and node.module.split(".")[0] == "dsude_jax":
        base = []
        node = ast.ImportFrom(module=".".join(node.module.split(".")[1:]) or None, names=node.names, level=0)
    else:
        return []
    target = base + (node.module.split(".") if node.module else [])
    # "from .. import name": a module of that package, or a name its __init__ exports
    return [target + [a.name] if not node.module and target + [a.name] else target for a in node.names]


def test_no_module_imports_from_a_layer_above_it():
    import ast

    bad = []
    for parts, tree in _modules():
        me = _layer(parts)
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                for target in _imported(parts, node):
                    if target and target[0] not in LAYERS:
                        target = []  # a name the package root exports
                    if _layer(target) > me:
                        bad.append(f"{'/'.join(parts)}.py:{node.lineno} imports {'.'.join(target) or 'dsude_jax'}")
    assert not bad, bad


def test_no_function_in_the_library_is_longer_than_60_lines():
    import ast

    long = [
        f"{'/'.join(parts)}.py:{n.lineno} {n.name} ({n.end_lineno - n.lineno + 1} lines)"
        for parts, tree in _modules()
        for n in ast.walk(tree)
        if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.end_lineno - n.lineno + 1 > MAX_FUNCTION_LINES
    ]
    assert not long, long
