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
from stbtools.geometry import check_translation, pose_from_pairs
from stbtools.io.atomic import read_json, read_regular_file

POSE_SUFFIXES = (".json", ".csv")
# A starting pose may scale the template (scale mode free or bounded) by at most this much either
# way: berries are 25 to 40 mm across, the template 34 to 42 mm; 1000 is a pose in millimetres.
MAX_POSE_SCALE = 2.0
MAX_POSE_BYTES = 1 << 20  # a pose or a few hundred picked pairs


def read_pose(path: str | Path, with_scale: bool = False) -> np.ndarray:
    """(4, 4) template-to-camera pose from a pose or pick file (see the module docstring);
    ``with_scale`` lets picked pairs give a scaled pose (Umeyama). :class:`InputError` naming it."""
    path = Path(path)
    if path.suffix.lower() != ".csv":
        return _checked(_json_pose(read_json(path), with_scale, path), with_scale, path)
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
    return _checked(pose_from_pairs(table[:, :3], table[:, 3:], with_scale, path), with_scale, path)


def _checked(pose: np.ndarray, with_scale: bool, path: Path) -> np.ndarray:
    """``pose`` if it is a rotation times a scale (1 unless ``with_scale``; at most
    :data:`MAX_POSE_SCALE` either way) and a plausible translation, else :class:`InputError`."""
    if not np.allclose(pose[3], [0, 0, 0, 1]):
        raise InputError("the pose's last row must be 0 0 0 1", path)
    scale = float(np.cbrt(np.linalg.det(pose[:3, :3])))
    if not scale > 0 or not np.allclose(pose[:3, :3] @ pose[:3, :3].T / scale**2, np.eye(3), atol=1e-3):
        raise InputError("the pose is not a rotation (times a scale) and a translation", path)
    if not with_scale and abs(scale - 1) > 1e-3:
        raise InputError(
            f"the pose scales the template by {scale:.4g}; a scaled start needs --scale-mode free or bounded", path
        )
    if not 1 / MAX_POSE_SCALE <= scale <= MAX_POSE_SCALE:
        raise InputError(
            f"the pose scales the template by {scale:.4g} (at most {MAX_POSE_SCALE:g} either way; millimetres?)", path
        )
    check_translation(pose, "the pose", path)
    return pose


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
    if init is None or not init.is_dir():  # a file, or what is no folder (a FIFO: refused when read)
        return init
    for suffix in POSE_SUFFIXES:
        if (init / f"{cloud.stem}{suffix}").is_file():
            return init / f"{cloud.stem}{suffix}"
    return None
