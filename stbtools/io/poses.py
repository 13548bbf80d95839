"""Pose files: a starting pose for the template aligner, as a 4x4 matrix or as picked point pairs.

- JSON: ``{"transform": [[...4x4...]]}`` or a bare 4x4 list (template-to-camera, metres);
- JSON picks: ``{"pairs": [{"template": [x, y, z], "partial": [x, y, z]}, ...]}``;
- CSV picks: rows ``template_x,template_y,template_z,partial_x,partial_y,partial_z`` (an optional
  header row, ``#`` comments).

Picked pairs become a pose by :func:`stbtools.geometry.pose_from_pairs` (at least 3, not on one line).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from stbtools.errors import InputError
from stbtools.geometry import pose_from_pairs
from stbtools.io.atomic import read_json, read_regular_file

POSE_SUFFIXES = (".json", ".csv")
MAX_POSE_BYTES = 1 << 20  # a pose or a few hundred picked pairs


def read_pose(path: str | Path, with_scale: bool = False) -> np.ndarray:
    """(4, 4) template-to-camera pose from a pose or pick file (see the module docstring);
    ``with_scale`` lets picked pairs give a scaled pose (Umeyama). :class:`InputError` naming it."""
    path = Path(path)
    if path.suffix.lower() != ".csv":
        return _json_pose(read_json(path), with_scale, path)
    try:
        text = read_regular_file(path, MAX_POSE_BYTES).decode("utf-8")
    except UnicodeDecodeError:
        raise InputError("not UTF-8 text", path) from None
    rows = [r for r in csv.reader(text.splitlines()) if r and not r[0].lstrip().startswith("#")]
    if rows and not _is_number(rows[0][0]):
        rows = rows[1:]
    try:
        table = np.array([[float(v) for v in r] for r in rows], dtype=np.float64).reshape(-1, 6)
    except ValueError:
        raise InputError("pick CSV rows must hold 6 numbers: template x y z, partial x y z", path) from None
    if not np.isfinite(table).all():
        raise InputError("pick CSV holds NaN or infinite values", path)
    return pose_from_pairs(table[:, :3], table[:, 3:], with_scale, path)


def _json_pose(data: object, with_scale: bool, path: Path) -> np.ndarray:
    if isinstance(data, dict) and "pairs" in data:
        try:
            a = np.array([p["template"] for p in data["pairs"]], dtype=np.float64).reshape(-1, 3)
            b = np.array([p["partial"] for p in data["pairs"]], dtype=np.float64).reshape(-1, 3)
        except (KeyError, TypeError, ValueError, OverflowError):
            raise InputError("each pair needs 'template' and 'partial' as [x, y, z] in metres", path) from None
        return pose_from_pairs(a, b, with_scale, path)
    matrix = data.get("transform") if isinstance(data, dict) else data
    try:
        pose = np.array(matrix, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        pose = np.empty(0)
    if pose.shape != (4, 4) or not np.isfinite(pose).all():
        raise InputError("expected a 4x4 'transform' or a list of 'pairs'", path)
    return pose


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def pose_file(init: Path | None, cloud: Path) -> Path | None:
    """The starting-pose file of one sample: ``init`` itself (one file for every sample), or
    ``init/<stem>.json|.csv`` (None when the folder has none for it)."""
    if init is None or init.is_file():
        return init
    for suffix in POSE_SUFFIXES:
        if (init / f"{cloud.stem}{suffix}").is_file():
            return init / f"{cloud.stem}{suffix}"
    return None
