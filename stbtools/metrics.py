"""Point-cloud completion metrics as the fruit-completion literature defines them.

Inputs are (n, 3) point arrays in metres. The functions return metres (``chamfer_l1``), square
metres (``chamfer_l2``) or fractions (``fscore``); ``score_completion`` converts to millimetres for
reports and says so in its field names. The published fruit-completion results (e.g. 1.10 mm for
PointAttN) are CD-L1: the mean of the two directed mean nearest-neighbour distances.

CD-L1 depends on the predicted cloud's size: the ground truth's distance to the prediction falls
as the prediction gets denser, with no floor other than the labels' own error (the exact surface of
a sphere against 893 of its points: 0.76 mm given as 893 points, 0.43 mm as 65,536;
tests/test_metrics.py). So the published evaluation first reduces every completion to the ground
truth's 893 points by farthest-point sampling, and ``score_completion`` reports that number too
(``cd_l1_fps_mm``); compare methods and papers by it, or at equal point counts.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import comb

import numpy as np

from stbtools.errors import InputError
from stbtools.geometry import farthest_point_sample

DEFINITIONS: dict[str, str] = {
    "cd_l1_mm": "CD-L1 (Chamfer distance): the mean of the two directed mean nearest-neighbour "
    "Euclidean distances, (mean_pred min_gt |p - g| + mean_gt min_pred |p - g|) / 2, in millimetres.",
    "cd_l1_fps_mm": "CD-L1 after the predicted cloud, where it has more points than the ground truth, "
    "is reduced to as many by farthest-point sampling from its first point: the published evaluation "
    "(PointAttN for strawberries, 1.10 mm), which compares clouds of equal size, in millimetres.",
    "cd_l2_mm2": "CD-L2: the sum of the two directed mean squared nearest-neighbour Euclidean "
    "distances, mean_pred min_gt |p - g|^2 + mean_gt min_pred |p - g|^2, in square millimetres.",
    "precision": "Precision at threshold d: the fraction of predicted points whose nearest "
    "ground-truth point is at most d away.",
    "recall": "Recall at threshold d: the fraction of ground-truth points whose nearest predicted "
    "point is at most d away.",
    "fscore": "F-score at threshold d: the harmonic mean 2PR / (P + R) of precision and recall at d, "
    "0 when both are 0.",
}

# The tree's leaf size and build options, measured fastest for 16k vs 16k berry-sized clouds on
# one core (bench/bench_metrics.py); any values give the same, exact distances.
_LEAFSIZE = 32
# From this many points in both clouds together, querying in tree order pays for its reordering
# (measured: 5 to 10 % slower at 893 + 893 points, a completion and its ground truth; 4 % faster
# at 2048 + 2048; 9 % at 16,384 + 16,384). Both orders give the same, exact distances.
_ORDERED_FROM = 4096


def _points(points: np.ndarray, name: str) -> np.ndarray:
    """``points`` as a (n, 3) float64 array with n >= 1 and finite values, else InputError."""
    try:
        array = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{name} is not a numeric array") from None
    if array.ndim != 2 or array.shape[1] != 3:
        raise InputError(f"{name} has shape {array.shape}, expected (n, 3)")
    if len(array) == 0:
        raise InputError(f"{name} has no points")
    bad = int((~np.isfinite(array).all(axis=1)).sum())
    if bad:
        raise InputError(f"{name} has {bad} NaN or infinite points")
    return array


def _tree(points: np.ndarray):
    from scipy.spatial import cKDTree  # here: scipy.spatial takes a quarter of a second to import

    return cKDTree(points, leafsize=_LEAFSIZE, balanced_tree=False)


def _nearest(a: np.ndarray, b: np.ndarray, tree_b=None) -> tuple[np.ndarray, np.ndarray]:
    """Both directed nearest distances of validated float64 clouds; ``tree_b``, b's tree when the
    caller has it (any tree of b gives the same, exact distances)."""
    tree_a = _tree(a)
    tree_b = _tree(b) if tree_b is None else tree_b
    if len(a) + len(b) < _ORDERED_FROM:
        return tree_b.query(a, workers=1)[0], tree_a.query(b, workers=1)[0]
    # Each cloud is queried in its own tree's order (tree.indices): consecutive queries are then
    # neighbours in space and walk the same branches of the other tree, which measured ~15 %
    # faster than the input order; the results are scattered back to the input order.
    da = np.empty(len(a))
    db = np.empty(len(b))
    da[tree_a.indices] = tree_b.query(a[tree_a.indices], workers=1)[0]
    db[tree_b.indices] = tree_a.query(b[tree_b.indices], workers=1)[0]
    return da, db


def nearest_distances(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-neighbour distances from each cloud to the other.

    Parameters
    ----------
    a : (n, 3) array_like of float, metres
    b : (m, 3) array_like of float, metres

    Returns
    -------
    da : (n,) float64 ndarray, metres
        ``da[i] = min_j ||a[i] - b[j]||`` (Euclidean, not squared).
    db : (m,) float64 ndarray, metres
        ``db[j] = min_i ||a[i] - b[j]||``.

    Raises
    ------
    InputError
        If a cloud is not (k, 3) with k >= 1 or holds NaN or infinite values.
    """
    return _nearest(_points(a, "first cloud"), _points(b, "second cloud"))


def chamfer_l1(a: np.ndarray, b: np.ndarray) -> float:
    """CD-L1, the field's "Chamfer distance": ``(mean(da) + mean(db)) / 2``, in metres.

    Parameters
    ----------
    a : (n, 3) array_like of float, metres
    b : (m, 3) array_like of float, metres

    Returns
    -------
    float
        Metres; symmetric in ``a`` and ``b``.
    """
    da, db = nearest_distances(a, b)
    return float((da.mean() + db.mean()) / 2.0)


def chamfer_l2(a: np.ndarray, b: np.ndarray) -> float:
    """CD-L2: ``mean(da**2) + mean(db**2)``, in square metres (a sum, not a mean, of the two sides).

    Parameters
    ----------
    a : (n, 3) array_like of float, metres
    b : (m, 3) array_like of float, metres

    Returns
    -------
    float
        Square metres; symmetric in ``a`` and ``b``.
    """
    da, db = nearest_distances(a, b)
    return float(np.mean(da**2) + np.mean(db**2))


def _threshold(threshold_m: float) -> float:
    value = float(threshold_m)
    if not (np.isfinite(value) and value > 0.0):
        raise InputError(f"F-score threshold must be a positive distance in metres, got {threshold_m!r}")
    return value


def _prf(d_pred: np.ndarray, d_gt: np.ndarray, threshold_m: float) -> tuple[float, float, float]:
    precision = float(np.mean(d_pred <= threshold_m))
    recall = float(np.mean(d_gt <= threshold_m))
    total = precision + recall
    return precision, recall, (2.0 * precision * recall / total if total > 0.0 else 0.0)


def fscore(pred: np.ndarray, gt: np.ndarray, threshold_m: float) -> float:
    """F-score at a distance threshold: ``2 P R / (P + R)``, 0 when ``P + R = 0``.

    P (precision) is the fraction of ``pred`` points within ``threshold_m`` (inclusive) of ``gt``,
    R (recall) the fraction of ``gt`` points within ``threshold_m`` of ``pred``.

    Parameters
    ----------
    pred : (n, 3) array_like of float, metres
        Predicted (completed) cloud.
    gt : (m, 3) array_like of float, metres
        Ground-truth cloud.
    threshold_m : float
        Positive distance threshold, metres.

    Returns
    -------
    float
        In [0, 1].
    """
    threshold = _threshold(threshold_m)
    d_pred, d_gt = _nearest(_points(pred, "predicted cloud"), _points(gt, "ground-truth cloud"))
    return _prf(d_pred, d_gt, threshold)[2]


@dataclass(frozen=True)
class CompletionScores:
    """The metrics of one predicted cloud against its ground truth, in report units.

    ``precision``, ``recall`` and ``fscore`` are tuples aligned with ``thresholds_mm``.
    See ``DEFINITIONS`` for each metric.
    """

    cd_l1_mm: float
    cd_l1_fps_mm: float
    cd_l2_mm2: float
    thresholds_mm: tuple[float, ...]
    precision: tuple[float, ...]
    recall: tuple[float, ...]
    fscore: tuple[float, ...]
    n_pred: int
    n_gt: int

    def fscore_at(self, threshold_mm: float) -> float:
        """The F-score at one of ``thresholds_mm`` (KeyError if it was not computed)."""
        for t, f in zip(self.thresholds_mm, self.fscore):
            if np.isclose(t, threshold_mm):
                return f
        raise KeyError(f"no F-score at {threshold_mm} mm (have {self.thresholds_mm})")

    def as_dict(self) -> dict[str, float | int]:
        """Flat record for metrics files: ``cd_l1_mm``, ``cd_l2_mm2``, ``fscore_1mm``,
        ``precision_1mm``, ``recall_1mm``, ... and the point counts."""
        out: dict[str, float | int] = {
            "cd_l1_mm": self.cd_l1_mm,
            "cd_l1_fps_mm": self.cd_l1_fps_mm,
            "cd_l2_mm2": self.cd_l2_mm2,
        }
        for t, p, r, f in zip(self.thresholds_mm, self.precision, self.recall, self.fscore):
            out[f"fscore_{t:g}mm"] = f
            out[f"precision_{t:g}mm"] = p
            out[f"recall_{t:g}mm"] = r
        out["n_pred"] = self.n_pred
        out["n_gt"] = self.n_gt
        return out


def score_completion(
    pred: np.ndarray, gt: np.ndarray, thresholds_m: tuple[float, ...] = (0.001, 0.002, 0.005)
) -> CompletionScores:
    """CD-L1 (also at the ground truth's size, ``cd_l1_fps_mm``), CD-L2 and precision / recall /
    F-score at each threshold.

    Parameters
    ----------
    pred : (n, 3) array_like of float, metres
        Predicted (completed) cloud.
    gt : (m, 3) array_like of float, metres
        Ground-truth cloud.
    thresholds_m : tuple of float, metres
        Positive F-score thresholds (default 1, 2 and 5 mm).

    Returns
    -------
    CompletionScores
        In millimetres (``cd_l1_mm``, ``thresholds_mm``) and square millimetres (``cd_l2_mm2``).
    """
    thresholds = tuple(_threshold(t) for t in thresholds_m)
    pred = _points(pred, "predicted cloud")
    gt = _points(gt, "ground-truth cloud")
    tree_gt = _tree(gt)
    d_pred, d_gt = _nearest(pred, gt, tree_gt)
    prf = [_prf(d_pred, d_gt, t) for t in thresholds]
    cd_l1 = float((d_pred.mean() + d_gt.mean()) / 2.0)
    cd_l1_fps = cd_l1  # a prediction no larger than the ground truth is compared as it is
    if len(pred) > len(gt):
        # Farthest-point sampled to the ground truth's size, against the same ground-truth tree.
        d_sampled, d_gt_sampled = _nearest(farthest_point_sample(pred, len(gt)), gt, tree_gt)
        cd_l1_fps = float((d_sampled.mean() + d_gt_sampled.mean()) / 2.0)
    return CompletionScores(
        cd_l1_mm=1e3 * cd_l1,
        cd_l1_fps_mm=1e3 * cd_l1_fps,
        cd_l2_mm2=1e6 * float(np.mean(d_pred**2) + np.mean(d_gt**2)),
        # Rounded so that 0.001 m reads 1 mm, not 1.0000000000000002.
        thresholds_mm=tuple(round(1e3 * t, 9) for t in thresholds),
        precision=tuple(p for p, _, _ in prf),
        recall=tuple(r for _, r, _ in prf),
        fscore=tuple(f for _, _, f in prf),
        n_pred=len(pred),
        n_gt=len(gt),
    )


def _ranks(values: np.ndarray) -> np.ndarray:
    """1-based ranks of ``values``, ties given the mean of the ranks they span."""
    order = np.argsort(values, kind="stable")
    ordered = values[order]
    starts = np.flatnonzero(np.r_[True, ordered[1:] != ordered[:-1]])
    ends = np.r_[starts[1:], len(values)]
    ranks = np.empty(len(values))
    ranks[order] = np.repeat((starts + ends + 1) / 2, ends - starts)
    return ranks


def spearman(a, b) -> float | None:
    """Spearman's rank correlation of two equal-length sequences (ties ranked by their mean, as
    ``scipy.stats.spearmanr`` does, without its import time); None with fewer than 3 values, a
    constant one or one that is not finite."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if len(a) != len(b):
        raise ValueError(f"spearman needs equal lengths, got {len(a)} and {len(b)}")
    if len(a) < 3 or not (np.isfinite(a).all() and np.isfinite(b).all()):
        return None
    ra, rb = _ranks(a) - (len(a) + 1) / 2, _ranks(b) - (len(b) + 1) / 2
    norm = np.sqrt((ra @ ra) * (rb @ rb))
    return None if norm == 0 else float(ra @ rb / norm)


def mcnemar_p(only_first: int, only_second: int) -> float:
    """Exact two-sided McNemar p-value of a paired comparison of two binary outcomes: of the pairs
    where they disagree, ``only_first`` were a success for the first alone and ``only_second`` for
    the second alone; under no difference each such pair is a fair coin (the binomial test of
    ``min`` against n/2, doubled, at most 1). Pairs where both agree carry no information."""
    if only_first < 0 or only_second < 0:
        raise ValueError(f"counts must be non-negative, got {only_first} and {only_second}")
    n = only_first + only_second
    if n == 0:
        return 1.0
    tail = sum(comb(n, k) for k in range(min(only_first, only_second) + 1))
    return min(1.0, 2 * tail / 2**n)
