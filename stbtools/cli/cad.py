"""`stbtools cad ...`: make, import and check strawberry CAD templates."""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path

import numpy as np
import typer
from rich.table import Table

from stbtools.cad import ShapeRanges, StrawberryShape, check_mesh, read_template, sample_shape, strawberry_mesh
from stbtools.cli.common import out, printable, reports_errors, typer_app
from stbtools.config import cli_options
from stbtools.errors import OutputConflictError
from stbtools.io.meshes import write_mesh
from stbtools.io.paths import same_file

app = typer_app("Strawberry CAD templates: generate, import (points or meshes) and check.")


def _refuse_overwrite(path: Path, overwrite: bool) -> None:
    if path.exists() and not overwrite:
        raise OutputConflictError("exists; pass --overwrite to replace it", path)


def _describe(mesh, title: str) -> None:
    table = Table(title=printable(title), show_header=False, box=None)
    table.add_row("vertices / triangles", f"{len(mesh.vertices)} / {len(mesh.faces)}")
    table.add_row("extent (mm)", " x ".join(f"{1e3 * e:.1f}" for e in mesh.extent_m()))
    table.add_row("watertight", "yes")
    out.print(table)


@app.command()
@reports_errors
@cli_options(StrawberryShape)
def generate(
    path: Path = typer.Argument(..., metavar="OUT", help="Mesh file to write (.ply, .obj or .stl)."),
    random: bool = typer.Option(
        False, help="Draw the shape from the default ranges with --seed instead of the options."
    ),
    seed: int = typer.Option(0, help="Seed of --random."),
    overwrite: bool = typer.Option(False, help="Replace OUT if it exists."),
    *,
    configs: list,
) -> None:
    """Write a procedural strawberry mesh (watertight, metres, long axis +y towards the calyx)."""
    shape = configs[0]
    if random:
        shape = sample_shape(np.random.default_rng(seed), ShapeRanges(), calyx=shape.calyx)
    _refuse_overwrite(path, overwrite)
    mesh = strawberry_mesh(shape)
    check_mesh(mesh, path)
    write_mesh(path, mesh)
    _describe(mesh, f"{path}")
    out.print("parameters: " + " ".join(_option(f.name, getattr(shape, f.name)) for f in fields(shape)), soft_wrap=True)


def _option(name: str, value: object) -> str:
    flag = name.replace("_", "-")
    if isinstance(value, bool):
        return f"--{flag}" if value else f"--no-{flag}"
    return f"--{flag} {value}"


@app.command("import")
@reports_errors
def import_(
    source: Path = typer.Argument(
        ...,
        metavar="INPUT",
        help="Point set (.xyz, .pcd, .npz, .ply without faces) or mesh (.ply, .obj, .stl, .glb, .off), or a shipped template's name.",
    ),
    path: Path = typer.Argument(..., metavar="OUT", help="Watertight mesh to write (.ply, .obj or .stl), metres."),
    from_mm: bool = typer.Option(False, "--from-mm", help="INPUT is in millimetres: convert it to metres."),
    poisson_depth: int = typer.Option(
        6, min=3, max=10, help="Octree depth of the surface reconstruction of point sets."
    ),
    overwrite: bool = typer.Option(False, help="Replace OUT if it exists."),
) -> None:
    """Make a watertight template mesh from a point set (pymeshlab) or repair a mesh (trimesh)."""
    if same_file(source, path):
        raise OutputConflictError("is INPUT itself; write the template to another file", path)
    _refuse_overwrite(path, overwrite)
    mesh = read_template(source, from_mm, poisson_depth)
    write_mesh(path, mesh)
    _describe(mesh, f"{source} -> {path}")


@app.command()
@reports_errors
def check(
    source: Path = typer.Argument(
        ...,
        metavar="INPUT",
        help="Template mesh or point set, or a shipped template's name (default, calyx, seed1, seed2, long_lean).",
    ),
    from_mm: bool = typer.Option(False, "--from-mm", help="INPUT is in millimetres."),
) -> None:
    """Check a template: readable, watertight after repair, the size of a strawberry in metres."""
    _describe(read_template(source, from_mm), f"{source}: OK")
