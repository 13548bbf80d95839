"""Fusing the perception of several registered views of one scene.

Each view is perceived on its own (:func:`~stbtools.segment.perceive`), its points moved into one
frame by its pose, and each berry's points from every view that detected it merged on a voxel grid
(one mean point per voxel, so that surfaces seen twice are not twice as dense). Berries are
associated across views by their instance ids, which registered synthetic views share (the mask
ids of ``synth scenes --views``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from stbtools.geometry import transform_points

# Voxel edge of the merge, metres: finer than the sensor's 1 mm depth steps are apart, so one
# view's points stay as they are and only the overlap of two views is thinned.
MERGE_VOXEL_M = 0.0005


def voxel_merge(points: np.ndarray, voxel_size_m: float = MERGE_VOXEL_M) -> np.ndarray:
    """(k, 3) the mean of the (n, 3) ``points`` in each voxel of edge ``voxel_size_m`` they fall in,
    in the order of the voxels' first points."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if not len(points):
        return points
    _, first, inverse, counts = np.unique(
        np.floor(points / voxel_size_m).astype(np.int64), axis=0, return_index=True, return_inverse=True,
        return_counts=True,
    )  # fmt: skip
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse.ravel(), points)
    return (sums / counts[:, None])[np.argsort(first, kind="stable")]


def fuse_by_id(
    views: Sequence[Mapping[int, np.ndarray]], to_frame: Sequence[np.ndarray], voxel_size_m: float = MERGE_VOXEL_M
) -> tuple[dict[int, np.ndarray], dict[int, tuple[int, ...]]]:
    """Each berry's points of every view that has it, moved by that view's (4, 4) ``to_frame`` into
    one frame and voxel-merged where two or more views have it (one view's points stay as they
    are); and the views (indices) each berry was in. Ids in id order."""
    seen_in: dict[int, list[int]] = {}
    for view, clouds in enumerate(views):
        for berry in clouds:
            seen_in.setdefault(berry, []).append(view)
    fused = {berry: fuse_points([views[v][berry] for v in seen], [to_frame[v] for v in seen], voxel_size_m)
             for berry, seen in sorted(seen_in.items())}  # fmt: skip
    return fused, {berry: tuple(seen) for berry, seen in sorted(seen_in.items())}


def fuse_points(
    clouds: Sequence[np.ndarray], to_frame: Sequence[np.ndarray], voxel_size_m: float = MERGE_VOXEL_M
) -> np.ndarray:
    """(k, 3) the (n_i, 3) ``clouds`` of the views moved by their (4, 4) ``to_frame``, and
    voxel-merged when there are two or more."""
    moved = [transform_points(pose, c) for c, pose in zip(clouds, to_frame)]
    if len(moved) == 1:
        return moved[0]
    return voxel_merge(np.concatenate(moved) if moved else np.empty((0, 3)), voxel_size_m)
