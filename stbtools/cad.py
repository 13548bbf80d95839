"""Strawberry CAD templates: a procedural fruit mesh, calyx and leaf meshes, and import and repair
of existing templates (point sets and meshes).

Object coordinates follow the published template (``seed-data/template/strawberry_fruit.xyz``):
metres, long axis along y with the tip at -y and the calyx end at +y, centred on the bounding box.
Meshes are plain arrays in a :class:`Mesh`; trimesh and pymeshlab objects stay inside functions.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import numpy as np
from scipy.spatial import cKDTree

from stbtools.config import POSITIVE, Range, check_config
from stbtools.data import template_path
from stbtools.errors import ConfigError, InputError
from stbtools.geometry import PLAUSIBLE_EXTENT_M
from stbtools.io.clouds import read_cloud
from stbtools.io.meshes import MESH_SUFFIXES, POINT_SUFFIXES, read_mesh
from stbtools.optional import require
from stbtools.types import Mesh

if TYPE_CHECKING:
    pass


def concatenate(meshes: list[Mesh]) -> Mesh:
    """One mesh holding every part (each part stays its own closed component)."""
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return Mesh(
        np.concatenate([m.vertices for m in meshes]), np.concatenate([m.faces + o for m, o in zip(meshes, offsets)])
    )


# --- the procedural fruit ------------------------------------------------------------------------


@dataclass(frozen=True)
class StrawberryShape:
    """Parameters of one procedural strawberry (defaults: close to the published template)."""

    length_m: float = 0.040
    """Tip-to-calyx length along the long axis (y), metres."""
    width_m: float = 0.034
    """Largest diameter across (x), metres."""
    depth_ratio: float = 1.08
    """Diameter in z over diameter in x: 1 is a round cross-section."""
    tip_exponent: float = 0.75
    """Profile exponent at the tip: 0.5 blunt and round, 1 conical, above 1 pointed."""
    shoulder_exponent: float = 0.35
    """Profile exponent at the calyx end: small gives broad flat shoulders, 0.5 rounded ones."""
    lean: Annotated[float, Range(-0.5, 0.5)] = 0.0
    """Sideways (x) offset of the tip as a share of the length: a crooked, asymmetric fruit."""
    dimple_depth_m: float = 0.0003
    """Depth of the achene dimples, metres; 0 for a smooth skin."""
    dimple_count: Annotated[int, Range(0, 100_000)] = 240
    """Number of achenes (seeds) on the skin."""
    calyx: bool = False
    """Add a calyx (sepals and a short stem) as separate closed parts on the top."""
    sepals: Annotated[int, Range(3, 64)] = 9
    """Number of sepals of the calyx."""

    def __post_init__(self) -> None:
        check_config(self)
        if not (0.005 <= self.width_m <= 0.1 and 0.005 <= self.length_m <= 0.15):
            raise ConfigError(
                f"strawberry {1e3 * self.width_m:.1f} x {1e3 * self.length_m:.1f} mm: width and length must be "
                "5 to 100 mm and 5 to 150 mm (sizes are metres)"
            )
        if self.tip_exponent <= 0 or self.shoulder_exponent <= 0 or self.depth_ratio <= 0:
            raise ConfigError("strawberry tip and shoulder exponents and depth ratio must be positive")
        if self.dimple_depth_m < 0 or self.dimple_depth_m > 0.1 * self.width_m:
            raise ConfigError(f"dimple depth {self.dimple_depth_m} m must be between 0 and a tenth of the width")


def _profile(shape: StrawberryShape, s: np.ndarray) -> np.ndarray:
    """Radius over half the width at axial position s in [0, 1] (0 = tip): s^p (1-s)^q, peak 1."""
    p, q = shape.tip_exponent, shape.shoulder_exponent
    peak = p / (p + q)
    return (s**p * (1 - s) ** q) / (peak**p * (1 - peak) ** q)


def strawberry_mesh(shape: StrawberryShape = StrawberryShape(), rings: int = 36, segments: int = 40) -> Mesh:
    """A watertight strawberry: a surface of revolution of the profile s^p (1-s)^q, with an
    elliptic cross-section, a leaning axis and achene dimples; with ``shape.calyx``, the sepals and
    short stem are added as separate closed parts.

    Parameters
    ----------
    shape : the fruit's parameters (metres).
    rings, segments : grid resolution along and around the axis.

    Returns
    -------
    Mesh with ``rings * segments + 2`` fruit vertices (first), the fruit's bounding box centred on
    the origin.
    """
    fruit, calyx = strawberry_parts(shape, rings, segments)
    return concatenate([fruit, calyx]) if shape.calyx else fruit


def strawberry_parts(shape: StrawberryShape, rings: int = 36, segments: int = 40) -> tuple[Mesh, Mesh]:
    """The fruit and its calyx (sepals and short stem) as two closed meshes in one frame, the
    fruit's bounding box centred on the origin (see :func:`strawberry_mesh`)."""
    t = np.arange(1, rings + 1) / (rings + 1)
    s = (1 - np.cos(np.pi * t)) / 2  # rings crowd towards the poles, where the curvature is
    phi = 2 * np.pi * np.arange(segments) / segments
    radius = _profile(shape, s)[:, None] * shape.width_m / 2
    lean = shape.lean * shape.length_m * (1 - s[:, None]) ** 2
    x = radius * np.cos(phi)
    z = radius * shape.depth_ratio * np.sin(phi)
    y = np.broadcast_to((s[:, None] - 0.5) * shape.length_m, x.shape)
    if shape.dimple_depth_m > 0:
        scale = 1 - _dimples(shape, np.stack([x, y, z], -1)) * shape.dimple_depth_m / np.maximum(radius, 1e-6)
        x, z = x * scale, z * scale
    grid = np.stack([x + lean, y, z], -1).reshape(-1, 3)
    tip = [shape.lean * shape.length_m, -shape.length_m / 2, 0.0]
    fruit = Mesh(np.vstack([grid, [tip, [0.0, shape.length_m / 2, 0.0]]]), _revolution_faces(rings, segments))
    centre = (fruit.vertices.min(0) + fruit.vertices.max(0)) / 2
    calyx = calyx_mesh(shape)
    return Mesh(fruit.vertices - centre, fruit.faces), Mesh(calyx.vertices - centre, calyx.faces)


def _revolution_faces(rings: int, segments: int) -> np.ndarray:
    """Triangles of a rings x segments grid closed by a tip vertex (index n) and a top vertex (n + 1),
    wound counter-clockwise from outside."""
    n = rings * segments
    idx = np.arange(n).reshape(rings, segments)
    a, b = idx[:-1], np.roll(idx[:-1], -1, axis=1)
    c, d = idx[1:], np.roll(idx[1:], -1, axis=1)
    quads = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    first, last = idx[0], idx[-1]
    tip = np.stack([np.full(segments, n), first, np.roll(first, -1)], -1)
    top = np.stack([np.full(segments, n + 1), np.roll(last, -1), last], -1)
    return np.concatenate([quads, tip, top])


def _dimples(shape: StrawberryShape, surface: np.ndarray) -> np.ndarray:
    """(rings, segments) dimple profile in [0, 1] of the (rings, segments, 3) unbent skin: a
    Gaussian pit at each achene, the achenes on a Fibonacci lattice between 5 % and 92 % of the
    length."""
    k = np.arange(shape.dimple_count) + 0.5
    s_a = 0.05 + 0.87 * k / shape.dimple_count
    phi_a = np.pi * (1 + 5**0.5) * k
    r_a = _profile(shape, s_a) * shape.width_m / 2
    achenes = np.stack([r_a * np.cos(phi_a), (s_a - 0.5) * shape.length_m, r_a * shape.depth_ratio * np.sin(phi_a)], 1)
    area = np.pi * shape.width_m * shape.length_m * 0.8  # about the skin's area
    sigma = 0.3 * np.sqrt(area / shape.dimple_count)
    distance = cKDTree(achenes).query(surface.reshape(-1, 3))[0]
    return np.exp(-((distance / sigma) ** 2)).reshape(surface.shape[:2])


def slab_mesh(outline: np.ndarray, thickness_m: float, bend_m: float = 0.0) -> Mesh:
    """A thin closed plate (a leaf, a sepal) in the x-y plane: the outline as top and bottom faces
    joined by a side wall, bent by z = bend * (x / half-width)^2.

    Parameters
    ----------
    outline : (k, 2) float, metres, a star-shaped polygon around its centroid, counter-clockwise.
    thickness_m : plate thickness, metres.
    bend_m : sag of the plate's sides in z, metres.
    """
    k = len(outline)
    centre = outline.mean(0)
    half = max(np.abs(outline[:, 0] - centre[0]).max(), 1e-9)
    ring = np.vstack([outline, centre])
    sag = bend_m * ((ring[:, 0] - centre[0]) / half) ** 2
    top = np.column_stack([ring, sag + thickness_m / 2])
    bottom = np.column_stack([ring, sag - thickness_m / 2])
    i = np.arange(k)
    j = (i + 1) % k
    faces = np.concatenate(
        [
            np.stack([np.full(k, k), i, j], 1),  # top, counter-clockwise seen from +z
            np.stack([np.full(k, 2 * k + 1), j + k + 1, i + k + 1], 1),  # bottom, seen from -z
            np.stack([i, i + k + 1, j], 1),
            np.stack([j, i + k + 1, j + k + 1], 1),  # side wall
        ]
    )
    return Mesh(np.vstack([top, bottom]), faces)


def leaf_outline(length_m: float, width_m: float, teeth: int = 0, points: int = 48) -> np.ndarray:
    """(points, 2) outline of a leaflet along +x from the origin: an ovate blade, serrated with
    ``teeth`` teeth per side (strawberry leaflets have 8 to 13)."""
    a = 2 * np.pi * np.arange(points) / points
    x = length_m * (1 - np.cos(a)) / 2
    y = width_m / 2 * np.sin(a) * (1 - 0.35 * np.cos(a))  # broadest beyond the middle
    if teeth:
        tooth = 1 + 0.08 * np.abs(np.sin(teeth * a))
        y = y * tooth
    return np.column_stack([x, y])


def calyx_mesh(shape: StrawberryShape) -> Mesh:
    """Sepals spread around the calyx end of the fruit plus a short stem, all closed, in the fruit's
    coordinates before centring (the calyx end at y = length / 2)."""
    top = shape.length_m / 2
    length = 0.45 * shape.width_m
    sepal = slab_mesh(leaf_outline(length, 0.3 * length, points=16), 0.0006, bend_m=0.0008)
    parts = []
    for k in range(shape.sepals):
        # Lay the sepal along +x, droop it 25 degrees below horizontal, then turn it about y.
        droop, turn = np.radians(-25.0), 2 * np.pi * k / shape.sepals
        r_droop = np.array([[np.cos(droop), -np.sin(droop), 0], [np.sin(droop), np.cos(droop), 0], [0, 0, 1]])
        r_turn = np.array([[np.cos(turn), 0, np.sin(turn)], [0, 1, 0], [-np.sin(turn), 0, np.cos(turn)]])
        rot = r_turn @ r_droop @ np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]])  # plate normal to +y
        parts.append(Mesh(sepal.vertices @ rot.T + [0, top - 0.001, 0], sepal.faces))
    parts.append(cylinder_mesh(np.array([0, top - 0.002, 0]), np.array([0, top + 0.008, 0]), 0.0012))
    return concatenate(parts)


def cylinder_mesh(start: np.ndarray, end: np.ndarray, radius_m: float, segments: int = 8) -> Mesh:
    """A closed cylinder (a stem) from ``start`` to ``end`` (3,), metres."""
    axis = end - start
    length = float(np.linalg.norm(axis))
    w = axis / length
    u = np.cross(w, [1.0, 0, 0] if abs(w[0]) < 0.9 else [0, 1.0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(w, u)
    a = 2 * np.pi * np.arange(segments) / segments
    ring = radius_m * (np.cos(a)[:, None] * u + np.sin(a)[:, None] * v)
    vertices = np.vstack([start + ring, end + ring, start, end])
    i = np.arange(segments)
    j = (i + 1) % segments
    n = segments
    faces = np.concatenate(
        [
            np.stack([i, j, j + n], 1),
            np.stack([i, j + n, i + n], 1),
            np.stack([np.full(n, 2 * n), j, i], 1),
            np.stack([np.full(n, 2 * n + 1), i + n, j + n], 1),
        ]
    )
    return Mesh(vertices, faces)


@dataclass(frozen=True)
class ShapeRanges:
    """Ranges of seeded shape variation (each a (min, max) pair), typical of real fruit."""

    width_m: Annotated[tuple[float, float], POSITIVE] = (0.025, 0.040)
    """Largest diameter, metres (real fruit: 25 to 40 mm across)."""
    aspect: Annotated[tuple[float, float], POSITIVE] = (1.0, 1.35)
    """Length over width."""
    depth_ratio: Annotated[tuple[float, float], POSITIVE] = (0.95, 1.12)
    """Cross-section diameter in z over x."""
    tip_exponent: Annotated[tuple[float, float], POSITIVE] = (0.6, 1.0)
    """Tip profile exponent (blunt to conical)."""
    shoulder_exponent: Annotated[tuple[float, float], POSITIVE] = (0.25, 0.5)
    """Shoulder profile exponent (flat to rounded)."""
    lean: Annotated[tuple[float, float], Range(-0.5, 0.5)] = (-0.08, 0.08)
    """Sideways tip offset as a share of the length."""
    dimple_depth_m: tuple[float, float] = (0.0002, 0.0005)
    """Achene dimple depth, metres."""

    def __post_init__(self) -> None:
        check_config(self)


def sample_shape(rng: np.random.Generator, ranges: ShapeRanges = ShapeRanges(), calyx: bool = False) -> StrawberryShape:
    """A seeded strawberry shape, each parameter uniform in its range."""
    u = lambda r: float(rng.uniform(*r))  # noqa: E731
    width = u(ranges.width_m)
    return StrawberryShape(
        length_m=width * u(ranges.aspect),
        width_m=width,
        depth_ratio=u(ranges.depth_ratio),
        tip_exponent=u(ranges.tip_exponent),
        shoulder_exponent=u(ranges.shoulder_exponent),
        lean=u(ranges.lean),
        dimple_depth_m=u(ranges.dimple_depth_m),
        calyx=calyx,
    )


# --- import, checks and repair -------------------------------------------------------------------


def check_mesh(mesh: Mesh, path: str | Path | None = None) -> None:
    """InputError unless the mesh is non-empty, finite, watertight, consistently wound outward."""
    trimesh = require("trimesh", "mesh")
    if len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise InputError("the mesh is empty (no triangles)", path)
    if not np.isfinite(mesh.vertices).all():
        raise InputError("the mesh has NaN or infinite vertices", path)
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    if not tm.is_watertight:
        _, counts = np.unique(tm.edges_sorted, axis=0, return_counts=True)
        open_edges = int((counts == 1).sum())
        raise InputError(f"the mesh is not watertight ({open_edges} edges belong to only one triangle)", path)
    if not tm.is_winding_consistent or tm.volume <= 0:
        raise InputError("the mesh's triangles are not wound consistently outward (negative or zero volume)", path)


def unit_scale(extent_m: np.ndarray, path: str | Path | None, from_mm: bool) -> float:
    """The factor that brings a template to metres: 1, or 0.001 with ``from_mm``.

    Raises InputError when the size is implausible for a strawberry in metres, saying when it looks
    like millimetres (and that ``--from-mm`` converts it).
    """
    size = float(np.max(extent_m))
    scale = 0.001 if from_mm else 1.0
    low, high = PLAUSIBLE_EXTENT_M
    if low <= size * scale <= high:
        return scale
    shown = " x ".join(f"{e:.4g}" for e in extent_m)
    if not from_mm and low * 1000 <= size <= high * 1000:
        raise InputError(
            f"extent {shown} is far too large for a strawberry in metres: it looks like "
            "millimetres (pass --from-mm to convert)",
            path,
        )
    unit = "mm" if from_mm else "m"
    raise InputError(f"extent {shown} {unit} is not the size of a strawberry (5 to 200 mm)", path)


def read_template(path: str | Path, from_mm: bool = False, poisson_depth: int = 6) -> Mesh:
    """Read a strawberry template as a watertight mesh in metres.

    Point sets (.xyz, .pcd, .npz, and .ply files without faces) are turned into a surface with
    pymeshlab (normals oriented outward from the centroid, screened Poisson reconstruction, then
    clean-up); meshes (.ply, .obj, .stl, .glb, .off) are repaired (merged vertices, degenerate and
    duplicate faces dropped, holes filled, winding fixed) and must then be watertight.

    Parameters
    ----------
    path : the template file, or a shipped template's name (:data:`stbtools.data.CAD_TEMPLATES`).
    from_mm : the file is in millimetres: convert to metres.
    poisson_depth : octree depth of the reconstruction of point sets (6 gives ~1.5 mm detail on a berry).

    Raises
    ------
    InputError naming the file: unreadable, empty, not watertight after repair, or of an
    implausible size (with a hint when it looks like millimetres).
    """
    path = template_path(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES + POINT_SUFFIXES:
        raise InputError(
            f"unknown template format (meshes: {', '.join(MESH_SUFFIXES)}; point sets: {', '.join(POINT_SUFFIXES)})",
            path,
        )
    mesh = read_mesh(path) if suffix in MESH_SUFFIXES else None
    if mesh is None:
        points = read_cloud(path).points if suffix != ".glb" else np.zeros((0, 3))
        if len(points) < 20:
            raise InputError(f"the template is empty: {len(points)} points and no triangles", path)
        scale = unit_scale(np.ptp(points, axis=0), path, from_mm)
        mesh = mesh_from_points(points * scale, poisson_depth)
    else:
        scale = unit_scale(mesh.extent_m(), path, from_mm)
        mesh = repair_mesh(Mesh(mesh.vertices * scale, mesh.faces))
    check_mesh(mesh, path)
    return mesh


def repair_mesh(mesh: Mesh) -> Mesh:
    """Merge duplicate vertices, drop degenerate and duplicate triangles, fill small holes and wind
    every triangle outward (trimesh). The result may still be open if a hole was too complex."""
    trimesh = require("trimesh", "mesh")
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)
    tm.update_faces(tm.nondegenerate_faces())
    tm.update_faces(tm.unique_faces())
    tm.remove_unreferenced_vertices()
    trimesh.repair.fill_holes(tm)
    trimesh.repair.fix_normals(tm)
    return Mesh(np.asarray(tm.vertices), np.asarray(tm.faces))


def mesh_from_points(points: np.ndarray, poisson_depth: int = 6) -> Mesh:
    """A watertight mesh through a closed point set (a scanned or published template).

    Parameters
    ----------
    points : (n, 3) float, metres, sampling a closed, star-shaped surface (normals are oriented
        away from the centroid).
    poisson_depth : octree depth of the screened Poisson reconstruction.

    Returns
    -------
    Mesh, cleaned (duplicate vertices and faces, null faces, non-manifold edges and vertices,
    unreferenced vertices removed; holes closed).
    """
    pymeshlab = require("pymeshlab", "mesh")
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(points, np.float64)))
    ms.compute_normal_for_point_clouds(k=12, smoothiter=2)
    normals = ms.current_mesh().vertex_normal_matrix()
    outward = np.sign(np.einsum("ij,ij->i", normals, points - points.mean(0)))[:, None]
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=points, v_normals_matrix=normals * np.where(outward == 0, 1, outward)))
    ms.generate_surface_reconstruction_screened_poisson(depth=poisson_depth, preclean=True)
    for step in (
        "meshing_remove_duplicate_vertices",
        "meshing_remove_duplicate_faces",
        "meshing_remove_null_faces",
        "meshing_repair_non_manifold_edges",
        "meshing_repair_non_manifold_vertices",
        "meshing_remove_unreferenced_vertices",
    ):
        getattr(ms, step)()
    ms.meshing_close_holes(maxholesize=100)
    out = ms.current_mesh()
    return repair_mesh(Mesh(out.vertex_matrix(), out.face_matrix()))
