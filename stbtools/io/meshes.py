"""Triangle meshes on disk (PLY, OBJ, STL, GLB/glTF, OFF through trimesh), for templates and
synthetic scenes. :class:`stbtools.types.Mesh` is what they read and write; a PLY may hold points
only, in which case it is a point cloud (:mod:`stbtools.io.clouds`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stbtools.errors import InputError
from stbtools.io.atomic import write_bytes
from stbtools.optional import require
from stbtools.types import Mesh

MESH_SUFFIXES = (".ply", ".obj", ".stl", ".glb", ".gltf", ".off")
WRITE_SUFFIXES = (".ply", ".obj", ".stl")
# Point sets a template may also be (a PLY without faces is one too).
POINT_SUFFIXES = (".xyz", ".pcd", ".npz")


def is_mesh(path: Path) -> bool:
    """Whether ``path`` holds triangles: a mesh format, or a PLY whose header declares faces."""
    suffix = path.suffix.lower()
    return suffix in MESH_SUFFIXES and (suffix != ".ply" or _ply_faces(path) > 0)


def _ply_faces(path: Path) -> int:
    try:
        with path.open("rb") as handle:
            head = handle.read(4096)
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror or exc}", path) from None
    for line in head.split(b"end_header")[0].splitlines():
        words = line.split()
        if len(words) >= 3 and words[:2] == [b"element", b"face"]:
            try:
                return int(words[2])
            except ValueError:
                raise InputError(
                    f"PLY header line {line.decode('ascii', 'replace')!r}: the face count is no number", path
                ) from None
    return 0


def read_mesh(path: str | Path) -> Mesh | None:
    """The mesh of ``path`` as stored (no repair), or None for a file of points only; a file that
    cannot be read, or faces that index missing vertices, raise :class:`InputError`."""
    trimesh = require("trimesh", "mesh")
    path = Path(path)
    if not path.is_file():
        raise InputError("no such file" if not path.exists() else "not a regular file", path)
    try:
        loaded = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # noqa: BLE001 - trimesh raises many types for malformed files
        raise InputError(
            f"cannot read the mesh: {' '.join(str(exc).split())[:200] or type(exc).__name__}", path
        ) from None
    if not hasattr(loaded, "faces") or len(loaded.faces) == 0:
        return None
    vertices, faces = np.asarray(loaded.vertices, np.float64), np.asarray(loaded.faces, np.int64)
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise InputError(f"faces index vertices that do not exist ({len(vertices)} vertices)", path)
    if not np.isfinite(vertices).all():
        raise InputError("the mesh has NaN or infinite vertices", path)
    return Mesh(vertices, faces)


def write_mesh(path: str | Path, mesh: Mesh) -> None:
    """Write a mesh by suffix (.ply binary, .obj, .stl), atomically; the same mesh gives the same bytes."""
    trimesh = require("trimesh", "mesh")
    path = Path(path)
    kind = path.suffix.lower().lstrip(".")
    if f".{kind}" not in WRITE_SUFFIXES:
        raise InputError("write meshes as .ply, .obj or .stl", path)
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    data = tm.export(file_type=kind, **({"include_normals": False} if kind == "obj" else {}))
    write_bytes(path, data if isinstance(data, bytes) else data.encode())


def sample_surface(mesh: Mesh, count: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(count, 3) points spread evenly over the surface and the (count, 3) outward normals of
    their triangles (trimesh's even sampling, seeded)."""
    trimesh = require("trimesh", "mesh")
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    points, faces = trimesh.sample.sample_surface_even(tm, count, seed=seed)
    return np.asarray(points), np.asarray(tm.face_normals[faces])
