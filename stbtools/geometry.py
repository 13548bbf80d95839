"""Small geometry shared by the stages: point spirals, farthest-point sampling and the checks every
berry cloud passes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stbtools.errors import InputError

MIN_BERRY_POINTS = 10
# A berry is 25 to 40 mm across: a cloud spanning more is not one berry in metres.
MAX_BERRY_EXTENT_M = 0.2


def fibonacci_directions(count: int, max_angle_rad: float = np.pi, offset: float = 0.5) -> np.ndarray:
    """(count, 3) unit vectors spread evenly over the cap of ``max_angle_rad`` about +z (pi: the
    whole sphere); ``offset`` in (0, 1) shifts the spiral (seeded grids)."""
    i = np.arange(count) + offset
    polar = np.arccos(1 - (1 - np.cos(max_angle_rad)) * i / count)
    azimuth = np.pi * (1 + 5**0.5) * i
    return np.stack([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), np.cos(polar)], axis=1)


def farthest_point_sample(points: np.ndarray, count: int) -> np.ndarray:
    """(min(n, count), 3) float64: ``count`` of the (n, 3) ``points`` by farthest-point sampling
    from the first point, each next one the farthest from those chosen (Open3D's, deterministic,
    as the published code's); all of them, in their order, when there are no more than ``count``."""
    points = np.asarray(points, dtype=np.float64)
    if len(points) <= count:
        return points
    import open3d as o3d  # here, so that modules using this load without it

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    return np.asarray(cloud.farthest_point_down_sample(int(count), 0).points)


def check_berry_cloud(partial: np.ndarray, source: str | Path | None = None) -> np.ndarray:
    """``partial`` as (n, 3) float64 with n >= 10 finite points spread over 3 mm to 0.2 m, else
    :class:`InputError` naming ``source``. (No camera-side check: the published data holds
    translated copies of berries, some behind the camera.)"""
    array = np.asarray(partial, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 3:
        raise InputError(f"partial cloud has shape {array.shape}, expected (n, 3)", source)
    if len(array) < MIN_BERRY_POINTS:
        raise InputError(f"partial cloud has {len(array)} points; at least {MIN_BERRY_POINTS} are needed", source)
    bad = int((~np.isfinite(array).all(axis=1)).sum())
    if bad:
        raise InputError(f"partial cloud has {bad} NaN or infinite points", source)
    extent = float((array.max(0) - array.min(0)).max())
    if extent < 0.003:
        raise InputError(f"partial cloud spans only {1e3 * extent:.2g} mm; nothing to fit", source)
    if extent > MAX_BERRY_EXTENT_M:
        raise InputError(f"partial cloud spans {extent:.3g} m, not one berry (is it in millimetres?)", source)
    return array
