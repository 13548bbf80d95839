"""The benchmarks are not run in CI (bench/README.md), so their imports of stbtools are checked
here: a rename in the library must not leave a benchmark that fails on its first line."""

from __future__ import annotations

import ast
import importlib
import importlib.util
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"


def _stbtools_imports(path: Path) -> list[tuple[str, str]]:
    tree = ast.parse(path.read_text(), str(path))
    return [
        (node.module, alias.name)
        for node in ast.walk(tree)
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "stbtools"
        for alias in node.names
    ]


@pytest.mark.parametrize("path", sorted(BENCH.glob("*.py")), ids=lambda p: p.name)
def test_every_name_a_benchmark_imports_from_stbtools_exists(path):
    missing = []
    for module, name in _stbtools_imports(path):
        imported = importlib.import_module(module)
        if hasattr(imported, name):
            continue
        if hasattr(imported, "__path__") and importlib.util.find_spec(f"{module}.{name}") is not None:
            continue  # a submodule of a package
        missing.append(f"{module}.{name}")
    assert not missing, f"{path.name} imports names stbtools does not have: {missing}"
