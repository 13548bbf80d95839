"""CAD templates: the procedural fruit, import of point sets and meshes, and bad templates."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from typer.testing import CliRunner

from stbtools.cad import (
    ShapeRanges,
    StrawberryShape,
    check_mesh,
    read_template,
    sample_shape,
    strawberry_mesh,
    strawberry_parts,
)
from stbtools.cli.cad import app
from stbtools.errors import ConfigError, InputError
from stbtools.io.clouds import write_ply
from stbtools.io.meshes import write_mesh
from stbtools.types import Cloud, Mesh

runner = CliRunner()


def _error_lines(result) -> list[str]:
    return [line for line in result.output.splitlines() if line.startswith("error:")]


def test_generated_fruit_is_watertight_with_the_asked_size():
    shape = StrawberryShape(length_m=0.042, width_m=0.031, depth_ratio=1.0, dimple_depth_m=0.0)
    mesh = strawberry_mesh(shape)
    check_mesh(mesh)
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    assert tm.is_watertight and tm.volume > 0
    extent = mesh.extent_m()
    assert extent[1] == pytest.approx(0.042, abs=1e-12)  # the poles are exact
    assert extent[0] == pytest.approx(0.031, rel=0.01) and extent[2] == pytest.approx(0.031, rel=0.01)
    np.testing.assert_allclose((mesh.vertices.min(0) + mesh.vertices.max(0)) / 2, 0, atol=1e-12)
    # The widest ring sits at s = p / (p + q) of the length from the tip (-y).
    widest = mesh.vertices[np.argmax(mesh.vertices[:, 0]), 1]
    assert widest == pytest.approx(-0.021 + 0.042 * 0.75 / 1.1, abs=0.002)


def test_dimples_lean_and_calyx():
    plain = strawberry_mesh(StrawberryShape(dimple_depth_m=0.0, depth_ratio=1.0))
    dimpled = strawberry_mesh(StrawberryShape(dimple_depth_m=0.0005, depth_ratio=1.0))
    # Undo each mesh's centring with its top pole (the last vertex, on the axis before centring).
    radial = [np.linalg.norm((m.vertices - m.vertices[-1])[:, [0, 2]], axis=1) for m in (plain, dimpled)]
    inward = radial[0] - radial[1]
    assert 0.00045 < inward.max() <= 0.0005 + 1e-9 and inward.min() > -1e-9  # pits, nothing pushed out
    leaning = strawberry_mesh(StrawberryShape(lean=0.1))
    tip = leaning.vertices[np.argmin(leaning.vertices[:, 1])]
    assert tip[0] - leaning.vertices[:, 0].mean() > 0.002
    fruit, calyx = strawberry_parts(StrawberryShape())
    with_calyx = strawberry_mesh(StrawberryShape(calyx=True))
    check_mesh(with_calyx)
    assert len(with_calyx.faces) == len(fruit.faces) + len(calyx.faces)
    assert calyx.vertices[:, 1].max() > fruit.vertices[:, 1].max() + 0.005  # the stem stub on top


def test_seeded_shapes_stay_in_their_ranges():
    ranges = ShapeRanges()
    shapes = [sample_shape(np.random.default_rng(s), ranges) for s in range(40)]
    widths = [s.width_m for s in shapes]
    assert min(widths) >= 0.025 and max(widths) <= 0.040 and np.ptp(widths) > 0.01
    assert sample_shape(np.random.default_rng(3), ranges) == shapes[3] != shapes[4]
    with pytest.raises(ConfigError, match="--width-m: min 0.04 is above max 0.03"):
        ShapeRanges(width_m=(0.04, 0.03)).check()


def test_point_set_becomes_a_watertight_mesh(tmp_path):
    truth = strawberry_mesh(StrawberryShape(dimple_depth_m=0.0))
    points = trimesh.Trimesh(truth.vertices, truth.faces).sample(900, seed=1)
    path = tmp_path / "berry.xyz"
    np.savetxt(path, points)
    mesh = read_template(path)
    check_mesh(mesh)
    np.testing.assert_allclose(mesh.extent_m(), truth.extent_m(), atol=0.0015)


@pytest.mark.slow
def test_published_template_points(seed_data):
    mesh = read_template(seed_data / "template" / "strawberry_fruit.xyz")
    np.testing.assert_allclose(mesh.extent_m(), [0.0338, 0.0417, 0.0370], atol=0.001)
    points = np.loadtxt(seed_data / "template" / "strawberry_fruit.xyz")
    surface = trimesh.Trimesh(mesh.vertices, mesh.faces).sample(20000, seed=0)
    assert cKDTree(surface).query(points)[0].mean() < 0.0005


def test_millimetre_templates_are_detected_and_converted(tmp_path):
    mesh = strawberry_mesh()
    path = tmp_path / "mm.ply"
    write_mesh(path, Mesh(mesh.vertices * 1000, mesh.faces))
    with pytest.raises(
        InputError,
        match=r"extent 33\.\d+ x 40 x 36\.\d+ is far too large .* looks like millimetres "
        r"\(pass --from-mm to convert\)",
    ):
        read_template(path)
    converted = read_template(path, from_mm=True)
    np.testing.assert_allclose(converted.extent_m(), mesh.extent_m(), atol=1e-6)


def test_open_and_empty_meshes_are_refused(tmp_path):
    mesh = strawberry_mesh()
    # Cut a band of triangles out: a hole far larger than the triangles and quads trimesh fills.
    keep = np.ones(len(mesh.faces), bool)
    keep[400:480] = False
    open_path = tmp_path / "open.obj"
    write_mesh(open_path, Mesh(mesh.vertices, mesh.faces[keep]))
    with pytest.raises(
        InputError, match=r"open.obj: the mesh is not watertight \(\d+ edges belong to only one triangle\)"
    ):
        read_template(open_path)
    empty = tmp_path / "empty.ply"
    write_ply(empty, Cloud(np.zeros((0, 3))))
    with pytest.raises(InputError, match="empty.ply: the template is empty: 0 points and no triangles"):
        read_template(empty)


def test_cli_generate_import_and_check(tmp_path):
    out = tmp_path / "berry.ply"
    result = runner.invoke(app, ["generate", str(out), "--random", "--seed", "4"])
    assert result.exit_code == 0, result.output
    shape = sample_shape(np.random.default_rng(4), ShapeRanges())
    assert f"--width-m {shape.width_m}" in result.output
    assert out.read_bytes() == _bytes_of(strawberry_mesh(shape), tmp_path / "again.ply")
    assert runner.invoke(app, ["generate", str(out)]).exit_code == 2  # no overwrite
    mm = tmp_path / "mm.stl"
    write_mesh(mm, Mesh(strawberry_mesh().vertices * 1000, strawberry_mesh().faces))
    result = runner.invoke(app, ["check", str(mm)])
    assert result.exit_code == 2 and len(_error_lines(result)) == 1
    assert _error_lines(result)[0].startswith(f"error: {mm}: extent ")
    converted = tmp_path / "m.obj"
    assert runner.invoke(app, ["import", str(mm), str(converted), "--from-mm"]).exit_code == 0
    check_mesh(read_template(converted))


def _bytes_of(mesh: Mesh, path) -> bytes:
    write_mesh(path, mesh)
    return path.read_bytes()
