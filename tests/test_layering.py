"""The package's layers, read from the source with ast (imports inside functions count too):
io/ and the modules below it import nothing above them, and synth/ never imports the planner."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "stbtools"
# What io/ may build on: itself and the shared foundation modules.
BELOW_IO = ("stbtools.errors", "stbtools.types", "stbtools.geometry", "stbtools.optional")


def stbtools_imports(path: Path) -> set[str]:
    """Every stbtools module ``path`` imports (``from stbtools import x`` counts as stbtools.x)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module == "stbtools":
                names.update(f"stbtools.{a.name}" for a in node.names)
            else:
                names.add(node.module)
    return {n for n in names if n == "stbtools" or n.startswith("stbtools.")}


def allowed(module: str, prefixes: tuple[str, ...]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def offending(paths: list[Path], prefixes: tuple[str, ...]) -> dict[str, list[str]]:
    found = {}
    for path in paths:
        bad = sorted(m for m in stbtools_imports(path) if not allowed(m, prefixes))
        if bad:
            found[str(path.relative_to(PACKAGE.parent))] = bad
    return found


def test_io_and_the_foundation_import_nothing_above_them():
    paths = sorted((PACKAGE / "io").glob("*.py")) + [PACKAGE / f"{m.split('.')[1]}.py" for m in BELOW_IO]
    assert offending(paths, ("stbtools.io", *BELOW_IO)) == {}


def test_synth_never_imports_the_planner():
    found = {
        path: [m for m in modules if allowed(m, ("stbtools.plan",))]
        for path, modules in offending(sorted((PACKAGE / "synth").glob("*.py")), ()).items()
    }
    assert {path: modules for path, modules in found.items() if modules} == {}


@pytest.mark.parametrize(
    ("source", "expected"),
    [
        ("from stbtools.synth.scene import Scene", {"stbtools.synth.scene"}),
        ("def f():\n    import stbtools.plan.robot", {"stbtools.plan.robot"}),
        ("from stbtools import batch", {"stbtools.batch"}),
        ("from . import sibling\nimport numpy", set()),
    ],
)
def test_the_import_reader_sees_every_form(tmp_path, source, expected):
    path = tmp_path / "m.py"
    path.write_text(source)
    assert stbtools_imports(path) == expected


def method_name_checks(path: Path, names: tuple[str, ...]) -> list[int]:
    """Lines of ``path`` that compare something called ``*method*`` with a completion method's name."""

    def named_method(node: ast.expr) -> bool:
        name = node.attr if isinstance(node, ast.Attribute) else node.id if isinstance(node, ast.Name) else ""
        return "method" in name

    def literals(node: ast.expr) -> set:
        items = node.elts if isinstance(node, ast.Tuple | ast.List | ast.Set) else [node]
        return {i.value for i in items if isinstance(i, ast.Constant)}

    lines = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Compare):
            sides = [node.left, *node.comparators]
            if any(named_method(s) for s in sides) and any(literals(s) & set(names) for s in sides):
                lines.append(node.lineno)
    return lines


def test_no_completion_method_is_named_outside_its_registry(tmp_path):
    from stbtools.complete import METHODS

    registry = PACKAGE / "complete" / "__init__.py"
    found = {
        str(path.relative_to(PACKAGE.parent)): lines
        for path in sorted(PACKAGE.rglob("*.py"))
        if path != registry and (lines := method_name_checks(path, tuple(METHODS)))
    }
    assert found == {}
    # The check sees the form it forbids.
    (tmp_path / "m.py").write_text('if config.complete.method == "learned" or method in ("mirror", "x"):\n    pass\n')
    assert method_name_checks(tmp_path / "m.py", tuple(METHODS)) == [1, 1]


def test_one_meaning_per_public_name():
    """No two library modules define a public class or function of the same name (the CLI's
    command functions aside, and the capture sources' ``detect``/``open_source``, one interface)."""
    homes: dict[str, list[str]] = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        if path.parent.name == "cli":
            continue
        for node in ast.parse(path.read_text(), str(path)).body:
            if isinstance(node, ast.FunctionDef | ast.ClassDef) and not node.name.startswith("_"):
                homes.setdefault(node.name, []).append(str(path.relative_to(PACKAGE.parent)))
    interface = {"detect", "open_source"}
    shared = {
        name: paths
        for name, paths in homes.items()
        if len(paths) > 1 and not (name in interface and all("/capture/" in p for p in paths))
    }
    assert shared == {}
