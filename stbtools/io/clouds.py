"""Point-cloud files: PLY (read and write), PCD, XYZ text and NPZ (read), and the published
completion-pair ``.npz`` format (read and write).

Readers fail loudly: a truncated, malformed or non-finite file raises :class:`InputError` naming the
file, where Open3D's reader would only warn and return an empty cloud.
"""

from __future__ import annotations

import io
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stbtools.errors import InputError
from stbtools.io.atomic import atomic_write
from stbtools.types import Cloud

CLOUD_SUFFIXES = (".ply", ".pcd", ".xyz", ".npz")

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


def read_cloud(path: str | Path) -> Cloud:
    """Read a point cloud by suffix (.ply, .pcd, .xyz, .npz). Points must be finite."""
    path = Path(path)
    readers = {".ply": _read_ply, ".pcd": _read_pcd, ".xyz": _read_xyz, ".npz": _read_npz}
    reader = readers.get(path.suffix.lower())
    if reader is None:
        raise InputError(f"unknown point-cloud format (expected one of {', '.join(readers)})", path)
    try:
        cloud = reader(path)
    except InputError:
        raise
    except FileNotFoundError:
        raise InputError("no such file", path) from None
    except (OSError, ValueError, KeyError, IndexError, zipfile.BadZipFile) as exc:
        raise InputError(f"malformed {path.suffix[1:].upper()} file: {exc}", path) from None
    bad = ~np.isfinite(cloud.points).all(axis=1)
    if bad.any():
        raise InputError(f"{int(bad.sum())} of {len(cloud)} points are NaN or infinite", path)
    return cloud


# --- PLY -----------------------------------------------------------------------------------------


def _read_ply(path: Path) -> Cloud:
    data = path.read_bytes()
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise InputError("not a PLY file (no 'ply' magic or no end_header)", path)
    body_start = data.index(b"\n", end) + 1
    header = data[:end].decode("ascii", errors="replace").splitlines()
    fmt, elements = None, []  # elements: [name, count, [(prop, dtype)]]
    for line in header[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            fmt = words[1]
        elif words[0] == "element":
            elements.append([words[1], int(words[2]), []])
        elif words[0] == "property":
            if not elements:
                raise InputError("property before any element", path)
            if words[1] == "list":
                elements[-1][2].append((words[-1], None))
            else:
                elements[-1][2].append((words[-1], _PLY_TYPES[words[1]]))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(f"unsupported PLY format {fmt!r}", path)
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise InputError("PLY has no vertex element", path)
    # Elements before the vertices would have to be skipped; in practice vertices come first.
    for name, count, props in elements[: names.index("vertex")]:
        if count and any(t is None for _, t in props):
            raise InputError(f"PLY element {name!r} with list properties precedes the vertices", path)
    _, count, props = elements[names.index("vertex")]
    if any(t is None for _, t in props):
        raise InputError("PLY vertex element has list properties", path)
    order = "<" if fmt == "binary_little_endian" else ">"
    dtype = np.dtype([(p, order + t) for p, t in props])
    skip = sum(c * np.dtype([(p, order + t) for p, t in pr]).itemsize for _, c, pr in
               elements[: names.index("vertex")])  # fmt: skip
    if fmt == "ascii":
        lines = data[body_start:].decode("ascii").split("\n")
        first = sum(c for _, c, _ in elements[: names.index("vertex")])
        rows = [ln.split() for ln in lines[first : first + count]]
        if len(rows) < count or any(len(r) < len(props) for r in rows):
            raise InputError(f"truncated PLY: fewer than the {count} vertices the header promises", path)
        table = np.array(rows, dtype=np.float64)
        vertices = np.empty(count, dtype=dtype)
        for i, (p, _) in enumerate(props):
            vertices[p] = table[:, i]
    else:
        needed = body_start + skip + count * dtype.itemsize
        if len(data) < needed:
            raise InputError(
                f"truncated PLY: {len(data)} bytes, the header promises at least {needed}", path
            )
        vertices = np.frombuffer(data, dtype=dtype, count=count, offset=body_start + skip)
    return _cloud_from_fields(vertices, path)


def _cloud_from_fields(vertices: np.ndarray, path: Path) -> Cloud:
    """Build a Cloud from a structured array with x, y, z and optional colour and normal fields."""
    fields = vertices.dtype.names or ()
    if not all(k in fields for k in "xyz"):
        raise InputError("cloud has no x, y, z fields", path)
    points = np.stack([vertices[k].astype(np.float64) for k in "xyz"], axis=1)
    colors = normals = None
    for names in (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue")):
        if all(k in fields for k in names):
            channels = np.stack([vertices[k] for k in names], axis=1)
            # Colours stored as floats are in [0, 1].
            colors = channels if channels.dtype.kind in "ui" else np.clip(channels * 255 + 0.5, 0, 255)
            break
    if all(k in fields for k in ("nx", "ny", "nz")):
        normals = np.stack([vertices[k].astype(np.float64) for k in ("nx", "ny", "nz")], axis=1)
    return Cloud(points, colors, normals)


def write_ply(path: str | Path, cloud: Cloud) -> None:
    """Write binary little-endian PLY: float32 x, y, z, optional uint8 rgb, float32 normals."""
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if cloud.colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if cloud.normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    table = np.empty(len(cloud), dtype=fields)
    for i, k in enumerate("xyz"):
        table[k] = cloud.points[:, i]
    if cloud.colors is not None:
        for i, k in enumerate(("red", "green", "blue")):
            table[k] = cloud.colors[:, i]
    if cloud.normals is not None:
        for i, k in enumerate(("nx", "ny", "nz")):
            table[k] = cloud.normals[:, i]
    ply_type = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", "comment stbtools", f"element vertex {len(cloud)}"]
    header += [f"property {ply_type[t]} {name}" for name, t in fields]
    header.append("end_header\n")
    with atomic_write(path) as handle:
        handle.write("\n".join(header).encode("ascii"))
        handle.write(table.tobytes())


# --- PCD, XYZ, NPZ -------------------------------------------------------------------------------


def _read_pcd(path: Path) -> Cloud:
    data = path.read_bytes()
    header: dict[str, list[str]] = {}
    offset = 0
    while "DATA" not in header:
        newline = data.find(b"\n", offset)
        if newline < 0:
            raise InputError("PCD header has no DATA line", path)
        words = data[offset:newline].decode("ascii", errors="replace").split()
        offset = newline + 1
        if words and not words[0].startswith("#"):
            header[words[0].upper()] = words[1:]
    names = header["FIELDS"]
    sizes = [int(s) for s in header["SIZE"]]
    kinds = header["TYPE"]
    counts = [int(c) for c in header.get("COUNT", ["1"] * len(names))]
    points = int(header["POINTS"][0]) if "POINTS" in header else int(header["WIDTH"][0]) * int(
        header.get("HEIGHT", ["1"])[0]
    )
    dtype = np.dtype(
        [(n, f"<{k.lower()}{s}", (c,)) if c > 1 else (n, f"<{k.lower()}{s}")
         for n, s, k, c in zip(names, sizes, kinds, counts)]
    )  # fmt: skip
    mode = header["DATA"][0]
    if mode == "ascii":
        table = np.loadtxt(io.BytesIO(data[offset:]), ndmin=2)
        if len(table) < points:
            raise InputError(f"truncated PCD: {len(table)} of {points} points", path)
        vertices = np.empty(points, dtype=dtype)
        column = 0
        for n, c in zip(names, counts):
            vertices[n] = table[:points, column] if c == 1 else table[:points, column : column + c]
            column += c
    elif mode == "binary":
        if len(data) - offset < points * dtype.itemsize:
            raise InputError(f"truncated PCD: the header promises {points} points", path)
        vertices = np.frombuffer(data, dtype=dtype, count=points, offset=offset)
    else:
        raise InputError(f"unsupported PCD DATA mode {mode!r} (ascii and binary are read)", path)
    cloud = _cloud_from_fields(vertices, path)
    packed = next((n for n in ("rgb", "rgba") if n in names), None)
    if packed is not None:  # PCL packs colour into the bits of one float
        bits = np.ascontiguousarray(vertices[packed]).view(np.uint32)
        colors = np.stack([(bits >> 16) & 255, (bits >> 8) & 255, bits & 255], axis=1)
        cloud = Cloud(cloud.points, colors, cloud.normals)
    if all(k in names for k in ("normal_x", "normal_y", "normal_z")):
        normals = np.stack([vertices[k] for k in ("normal_x", "normal_y", "normal_z")], axis=1)
        cloud = Cloud(cloud.points, cloud.colors, normals)
    return cloud


def _read_xyz(path: Path) -> Cloud:
    table = np.loadtxt(path, ndmin=2, comments="#")
    if table.shape[1] < 3:
        raise InputError(f"expected at least 3 columns (x y z), got {table.shape[1]}", path)
    return Cloud(table[:, :3])


def _read_npz(path: Path) -> Cloud:
    with np.load(path, allow_pickle=False) as archive:
        for key in ("points", "xyz", "src_pcd"):
            if key in archive:
                return Cloud(_points_array(archive[key], key, path))
        raise InputError(f"no point array (expected 'points' or 'src_pcd'; has {sorted(archive)})", path)


def _points_array(array: np.ndarray, key: str, path: Path) -> np.ndarray:
    if array.ndim != 2 or array.shape[1] != 3:
        raise InputError(f"'{key}' has shape {array.shape}, expected (n, 3)", path)
    return array.astype(np.float64)


# --- the published completion-pair format --------------------------------------------------------


@dataclass(frozen=True, eq=False)
class CompletionPair:
    """A partial berry cloud with, when known, its complete ground truth and the template pose.

    ``partial`` (n, 3) and ``complete`` (m, 3) float64 metres, camera frame; ``transform`` (4, 4)
    template-to-camera.
    """

    partial: np.ndarray
    complete: np.ndarray | None = None
    transform: np.ndarray | None = None


def read_pair(path: str | Path) -> CompletionPair:
    """Read a published-format ``.npz`` (``src_pcd``, ``model_pcd_transformed``, ``transform_gt``).

    A (3, 4) ``transform_gt`` (the simulated files) is completed to (4, 4).
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as archive:
            if "src_pcd" not in archive:
                raise InputError(f"not a completion pair: no 'src_pcd' (has {sorted(archive)})", path)
            partial = _points_array(archive["src_pcd"], "src_pcd", path)
            complete = transform = None
            if "model_pcd_transformed" in archive:
                complete = _points_array(archive["model_pcd_transformed"], "model_pcd_transformed", path)
            if "transform_gt" in archive:
                transform = _as_4x4(archive["transform_gt"], path)
    except FileNotFoundError:
        raise InputError("no such file", path) from None
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise InputError(f"malformed .npz: {exc}", path) from None
    for name, array in (("src_pcd", partial), ("model_pcd_transformed", complete)):
        if array is not None and not np.isfinite(array).all():
            raise InputError(f"'{name}' holds NaN or infinite values", path)
    return CompletionPair(partial, complete, transform)


def _as_4x4(matrix: np.ndarray, path: Path) -> np.ndarray:
    if matrix.shape not in ((4, 4), (3, 4)):
        raise InputError(f"'transform_gt' has shape {matrix.shape}, expected (4, 4) or (3, 4)", path)
    out = np.eye(4)
    out[:3] = matrix[:3]
    return out


def write_pair(path: str | Path, pair: CompletionPair) -> None:
    """Write a published-format ``.npz``; equal arrays give equal bytes."""
    arrays = {"src_pcd": pair.partial}
    if pair.complete is not None:
        arrays["model_pcd_transformed"] = pair.complete
    if pair.transform is not None:
        arrays["transform_gt"] = pair.transform
    write_npz(path, {k: np.asarray(v, dtype=np.float64) for k, v in arrays.items()})


def write_npz(path: str | Path, arrays: dict[str, np.ndarray]) -> None:
    """``numpy.savez`` with fixed zip timestamps, so that the same arrays give the same bytes."""
    with atomic_write(path) as handle, zipfile.ZipFile(handle, "w", zipfile.ZIP_STORED) as archive:
        for name, array in arrays.items():
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, np.ascontiguousarray(array), allow_pickle=False)
            archive.writestr(zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0)), buffer.getvalue())


def read_partial(path: str | Path) -> CompletionPair:
    """A partial berry cloud from any cloud file: a published-format ``.npz`` pair with its ground
    truth and pose, or the points of a PLY, PCD or XYZ file (no truth)."""
    path = Path(path)
    if path.suffix.lower() == ".npz":
        return read_pair(path)
    return CompletionPair(read_cloud(path).points)
