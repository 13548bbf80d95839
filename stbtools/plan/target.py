"""Target selection: k* = argmin over ripe berries k of ||c_k - p_ee||, c_k the centroid of berry
k's (completed) cloud and p_ee the end-effector position, both in the base frame."""

from __future__ import annotations

import numpy as np


def select_target(labels: list[str], centroids: np.ndarray, ee_position: np.ndarray) -> int | None:
    """Index of the ripe berry nearest the end effector, or None when none is ripe.

    Parameters
    ----------
    labels : ripeness of each berry ('ripe' or 'unripe').
    centroids : (k, 3) float, metres, the frame of ``ee_position``.
    ee_position : (3,) float, metres.

    Ties go to the lower index, so the choice is deterministic.
    """
    ripe = np.flatnonzero(np.array(labels) == "ripe")
    if not len(ripe):
        return None
    distance = np.linalg.norm(np.asarray(centroids)[ripe] - ee_position, axis=1)
    return int(ripe[np.argmin(distance)])
