"""Packaging: pyproject.toml names every package, maps the top-level cad/ and templates/ into the
package, and the wheel built from it carries every shipped file; a source checkout reads them at the
top level, with no copies or signposts left under stbtools/data."""

from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

from stbtools.data import CAD_TEMPLATES, data_path, template_path

ROOT = Path(__file__).resolve().parents[1]
SETUPTOOLS = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
MAPPED = {"stbtools.data.cad": "cad", "stbtools.data.templates": "templates"}


def test_pyproject_names_every_package_and_maps_the_top_level_homes():
    in_tree = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "stbtools").rglob("__init__.py")}
    assert set(SETUPTOOLS["packages"]) == in_tree | set(MAPPED) | {
        "stbtools.data.weights",
        "stbtools.data.weights.labels",
    }
    assert SETUPTOOLS["package-dir"] == MAPPED


def test_a_checkout_reads_cad_and_templates_from_the_top_level():
    for name, file in CAD_TEMPLATES.items():
        assert template_path(name) == ROOT / "cad" / file and template_path(name).is_file()
    assert data_path("templates") == ROOT / "templates"
    assert {p.name for p in (ROOT / "templates").glob("*.j2")} >= {"report.html.j2", "report.md.j2", "review.html.j2"}
    assert not (ROOT / "stbtools" / "data" / "cad").exists() and not (ROOT / "stbtools" / "data" / "templates").exists()


def test_the_wheel_carries_every_shipped_file(tmp_path):
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("needs a git checkout to list the tracked files")
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, capture_output=True, text=True)
    src = tmp_path / "src"
    for name in files.stdout.splitlines():
        if (ROOT / name).is_file():
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, src / name)
    build = [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(tmp_path)]
    subprocess.run([*build, str(src)], check=True, capture_output=True)
    (wheel,) = tmp_path.glob("stbtools-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    shipped = {
        f"stbtools/data/{folder}/{p.name}"
        for folder in ("cad", "templates")
        for p in (ROOT / folder).iterdir()
        if p.suffix in (".ply", ".obj", ".j2")
    }
    weights = ROOT / "stbtools" / "data" / "weights"
    shipped |= {f"stbtools/data/{p.relative_to(weights.parent).as_posix()}" for p in weights.rglob("*") if p.is_file()}
    assert shipped | {"stbtools/data/z1.urdf", "stbtools/data/cad/README.md"} <= names
    assert {f"stbtools/data/cad/{f}" for f in CAD_TEMPLATES.values()} <= names
    assert not any(n.startswith(("cad/", "templates/")) for n in names)  # inside the package, not beside it
