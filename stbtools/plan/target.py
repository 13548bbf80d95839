"""Target selection: k* = argmin over ripe berries k of ||c_k - p_ee||, c_k the centroid of berry
k's (completed) cloud and p_ee the end-effector position, both in the base frame.

With the completions' uncertainty (the authors' ``rank_stddev``), the ripe berries whose distance
is within a tolerance of the nearest one's count as equally near, and among them the one whose
completion is surest (the lowest mean sigma) is chosen.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def select_target(
    labels: list[str],
    centroids: np.ndarray,
    ee_position: np.ndarray,
    sigma_mm: Sequence[float | None] | None = None,
    tolerance_m: float = 0.0,
) -> int | None:
    """Index of the ripe berry nearest the end effector, or None when none is ripe.

    Parameters
    ----------
    labels : ripeness of each berry ('ripe' or 'unripe').
    centroids : (k, 3) float, metres, the frame of ``ee_position``.
    ee_position : (3,) float, metres.
    sigma_mm : each berry's mean sigma (mm), None for a berry without one; None: nearest only.
    tolerance_m : with ``sigma_mm``, ripe berries at most this much farther than the nearest one
        (metres) are as near, and the one with the lowest mean sigma among them is chosen (a
        berry without sigma after every berry with one).

    Ties go to the nearer berry, then the lower index, so the choice is deterministic.
    """
    ripe = np.flatnonzero(np.array(labels) == "ripe")
    if not len(ripe):
        return None
    distance = np.linalg.norm(np.asarray(centroids)[ripe] - ee_position, axis=1)
    if sigma_mm is None:
        return int(ripe[np.argmin(distance)])
    near = np.flatnonzero(distance <= distance.min() + tolerance_m)
    spread = [np.inf if sigma_mm[ripe[k]] is None else float(sigma_mm[ripe[k]]) for k in near]
    return int(ripe[min(zip(spread, distance[near], near))[2]])
