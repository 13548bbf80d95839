"""Completion metrics against brute force, Open3D, hand-made answers and the published data."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from stbtools.errors import InputError
from stbtools.geometry import farthest_point_sample
from stbtools.metrics import (
    DEFINITIONS,
    CompletionScores,
    chamfer_l1,
    chamfer_l2,
    fscore,
    nearest_distances,
    score_completion,
)

MM = 1e-3


def _clouds(seed: int, n: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.normal(scale=0.02, size=(n, 3)), rng.normal(scale=0.02, size=(m, 3)) + 0.003


@pytest.mark.parametrize("seed, n, m", [(0, 1, 1), (1, 1, 50), (2, 37, 5), (3, 400, 613), (4, 1000, 1000)])
def test_nearest_distances_match_brute_force(seed, n, m):
    a, b = _clouds(seed, n, m)
    d = cdist(a, b)
    da, db = nearest_distances(a, b)
    assert da.shape == (n,) and db.shape == (m,)
    np.testing.assert_allclose(da, d.min(axis=1), rtol=0, atol=1e-12)
    np.testing.assert_allclose(db, d.min(axis=0), rtol=0, atol=1e-12)
    assert chamfer_l1(a, b) == pytest.approx((d.min(1).mean() + d.min(0).mean()) / 2, abs=1e-12)
    assert chamfer_l2(a, b) == pytest.approx((d.min(1) ** 2).mean() + (d.min(0) ** 2).mean(), abs=1e-12)


def test_nearest_distances_match_open3d():
    o3d = pytest.importorskip("open3d")
    a, b = _clouds(5, 3000, 2500)
    pa = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(a))
    pb = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(b))
    da, db = nearest_distances(a, b)
    np.testing.assert_allclose(da, np.asarray(pa.compute_point_cloud_distance(pb)), rtol=0, atol=1e-12)
    np.testing.assert_allclose(db, np.asarray(pb.compute_point_cloud_distance(pa)), rtol=0, atol=1e-12)


def test_two_points_3mm_apart():
    a, b = np.zeros((1, 3)), np.array([[0.0, 3 * MM, 0.0]])
    assert chamfer_l1(a, b) == pytest.approx(3 * MM, abs=1e-15)
    assert chamfer_l2(a, b) == pytest.approx(2 * (3 * MM) ** 2, abs=1e-18)
    s = score_completion(a, b)
    assert s.cd_l1_mm == pytest.approx(3.0, abs=1e-12)
    assert s.cd_l2_mm2 == pytest.approx(18.0, abs=1e-9)
    assert s.thresholds_mm == (1.0, 2.0, 5.0)
    assert s.fscore == (0.0, 0.0, 1.0)


def test_cloud_against_itself_and_shifted_copy():
    a, _ = _clouds(6, 500, 1)
    same = score_completion(a, a)
    assert same.cd_l1_mm == 0.0 and same.cd_l2_mm2 == 0.0
    assert same.fscore == same.precision == same.recall == (1.0, 1.0, 1.0)
    # Shifted by 1.5 mm: every point's nearest is at most 1.5 mm away (its copy), and for sparse
    # points spread over ~2 cm nothing closer than 1 mm exists.
    sparse = np.stack(np.meshgrid(*[np.arange(4) * 5 * MM] * 3), axis=-1).reshape(-1, 3)
    shifted = sparse + [1.5 * MM, 0.0, 0.0]
    s = score_completion(shifted, sparse)
    assert s.cd_l1_mm == pytest.approx(1.5, abs=1e-9)
    assert s.fscore_at(1.0) == 0.0 and s.fscore_at(2.0) == 1.0 and s.fscore_at(5.0) == 1.0
    assert fscore(shifted, sparse, 0.001) == 0.0 and fscore(shifted, sparse, 0.002) == 1.0


def test_fscore_edge_cases():
    gt = np.zeros((4, 3))
    # All predictions near one gt point of four that are all at the origin: P = R = 1.
    assert fscore(np.array([[0.0, 0.0, 0.5 * MM]]), gt, MM) == 1.0
    # Half the prediction far away: P = 0.5, R = 1, F = 2/3.
    pred = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    assert fscore(pred, gt, MM) == pytest.approx(2 / 3)
    # Half the ground truth missed: P = 1, R = 0.5.
    s = score_completion(np.zeros((3, 3)), np.array([[0.0, 0, 0], [0.1, 0, 0]]), (MM,))
    assert (s.precision, s.recall) == ((1.0,), (0.5,)) and s.fscore[0] == pytest.approx(2 / 3)
    # Nothing within the threshold: P + R = 0 gives F = 0, not NaN.
    assert fscore(np.ones((2, 3)), gt, MM) == 0.0
    # The threshold is inclusive (binary-exact distances: 0.5 = 2**-1).
    assert fscore(np.array([[0.5, 0.0, 0.0]]), np.zeros((1, 3)), 0.5) == 1.0


def test_scores_record_and_definitions():
    a, b = _clouds(7, 200, 300)
    s = score_completion(a, b)
    assert isinstance(s, CompletionScores)
    with pytest.raises(AttributeError):
        s.cd_l1_mm = 0.0  # frozen
    assert s.cd_l1_mm == pytest.approx(1e3 * chamfer_l1(a, b), rel=1e-12)
    assert s.cd_l2_mm2 == pytest.approx(1e6 * chamfer_l2(a, b), rel=1e-12)
    for t_mm, f in zip(s.thresholds_mm, s.fscore):
        assert f == pytest.approx(fscore(a, b, t_mm * MM), abs=1e-15)
    record = s.as_dict()
    assert {
        "cd_l1_mm",
        "cd_l1_fps_mm",
        "cd_l2_mm2",
        "fscore_1mm",
        "precision_2mm",
        "recall_5mm",
        "n_pred",
        "n_gt",
    } <= set(record)
    assert (record["n_pred"], record["n_gt"]) == (200, 300)
    assert s.cd_l1_fps_mm == s.cd_l1_mm  # no more predicted points than ground truth: nothing to reduce
    assert {"cd_l1_mm", "cd_l1_fps_mm", "cd_l2_mm2", "precision", "recall", "fscore"} == set(DEFINITIONS)
    with pytest.raises(KeyError):
        s.fscore_at(3.0)


def test_farthest_point_sample_matches_the_plain_algorithm():
    points = np.random.default_rng(3).normal(size=(500, 3))
    chosen, distance = [0], np.linalg.norm(points - points[0], axis=1)
    while len(chosen) < 40:  # each next point: the farthest from those chosen, from the first point
        chosen.append(int(np.argmax(distance)))
        distance = np.minimum(distance, np.linalg.norm(points - points[chosen[-1]], axis=1))
    sample = farthest_point_sample(points, 40)
    assert sorted(map(tuple, sample)) == sorted(map(tuple, points[chosen]))
    assert np.array_equal(farthest_point_sample(points[:30], 40), points[:30])


def test_cd_at_the_ground_truths_size_does_not_reward_more_points():
    """The exact surface of a 17 mm sphere against 893 points of it: plain CD-L1 falls with the
    prediction's density alone (measured 0.76 mm at 893 points, 0.43 at 65,536), the published
    protocol's stays where the equal-size comparison puts it (0.75 to 0.80)."""
    from scipy.spatial.transform import Rotation

    from stbtools.complete.geometric import fibonacci_sphere

    gt = fibonacci_sphere(893) * 0.017
    turn = Rotation.from_rotvec([0.3, 0.2, 0.1]).as_matrix()  # so that no point coincides with the truth's
    scores = [score_completion(fibonacci_sphere(n) * 0.017 @ turn.T, gt) for n in (893, 16384, 65536)]
    assert scores[0].cd_l1_fps_mm == scores[0].cd_l1_mm == pytest.approx(0.76, abs=0.01)
    assert scores[2].cd_l1_mm < 0.6 * scores[0].cd_l1_mm
    assert all(s.cd_l1_fps_mm == pytest.approx(0.77, abs=0.04) for s in scores)
    twice = np.concatenate([gt, gt + 1e-6])  # every point twice: sampling keeps one of each
    assert score_completion(twice, gt).cd_l1_fps_mm == pytest.approx(0.0, abs=1e-3)


@pytest.mark.parametrize(
    "bad, message",
    [
        (np.zeros((0, 3)), "predicted cloud has no points"),
        (np.zeros((4, 2)), r"predicted cloud has shape \(4, 2\), expected \(n, 3\)"),
        (np.zeros(3), r"predicted cloud has shape \(3,\)"),
        (
            np.array([[np.nan, 0, 0], [0, np.inf, 0], [0, 0, 0], [np.nan] * 3]),
            "predicted cloud has 3 NaN or infinite points",
        ),
        ([["a", "b", "c"]], "predicted cloud is not a numeric array"),
    ],
)
def test_bad_input_raises_input_error(bad, message):
    with pytest.raises(InputError, match=message):
        score_completion(bad, np.zeros((2, 3)))
    with pytest.raises(InputError, match=message.replace("predicted", "ground-truth")):
        fscore(np.zeros((2, 3)), bad, MM)
    with pytest.raises(InputError, match=message.replace("predicted", "second")):
        nearest_distances(np.zeros((2, 3)), bad)


@pytest.mark.parametrize("threshold", [0.0, -MM, float("nan"), float("inf")])
def test_bad_threshold_raises_input_error(threshold):
    with pytest.raises(InputError, match="threshold"):
        fscore(np.zeros((1, 3)), np.zeros((1, 3)), threshold)
    with pytest.raises(InputError, match="threshold"):
        score_completion(np.zeros((1, 3)), np.zeros((1, 3)), (MM, threshold))


# Mean CD-L1 of the partial cloud alone (src_pcd) against the complete truth over the 67 test
# pairs, measured with this module: 6.4295 mm. The published "partial alone" number is
# 6.43 mm, so the published CD-L1 definition is the one implemented here.
SEED_PARTIAL_CD_L1_MM = 6.4295


def test_published_partial_alone_cd_l1(seed_data):
    from stbtools.io.clouds import read_pair

    files = sorted((seed_data / "test").glob("processed_dataset_*.npz"))
    assert len(files) == 67
    pairs = [read_pair(f) for f in files]
    cds = [score_completion(p.partial, p.complete).cd_l1_mm for p in pairs]
    assert np.mean(cds) == pytest.approx(SEED_PARTIAL_CD_L1_MM, abs=0.05)
    assert np.mean(cds) == pytest.approx(6.43, abs=0.005)


def test_spearman_matches_scipy_with_ties_and_has_known_answers():
    from scipy.stats import spearmanr

    from stbtools.metrics import spearman

    rng = np.random.default_rng(0)
    for size in (3, 5, 20, 67):
        a, b = rng.integers(0, 6, size).astype(float), rng.normal(size=size)  # a has ties
        if np.ptp(a) == 0:
            continue
        assert spearman(a, b) == pytest.approx(spearmanr(a, b).statistic, abs=1e-12)
    x = rng.normal(size=10)
    assert spearman(x, np.exp(x)) == pytest.approx(1.0) and spearman(x, -(x**3)) == pytest.approx(-1.0)
    assert spearman([1, 2], [2, 1]) is None and spearman([1, 1, 1], [1, 2, 3]) is None
    assert spearman([1, 2, np.nan], [1, 2, 3]) is None
    with pytest.raises(ValueError):
        spearman([1, 2, 3], [1, 2])


def test_mcnemar_p_is_the_exact_binomial_test_of_the_discordant_pairs():
    from scipy.stats import binomtest

    from stbtools.metrics import mcnemar_p

    for a, b in ((11, 16), (22, 14), (7, 0), (3, 3), (0, 1), (40, 25)):
        assert mcnemar_p(a, b) == pytest.approx(binomtest(a, a + b, 0.5).pvalue, rel=1e-12)
        assert mcnemar_p(a, b) == mcnemar_p(b, a)
    assert mcnemar_p(7, 0) == pytest.approx(2 / 2**7)  # all 7 disagreements one way
    assert mcnemar_p(0, 0) == 1.0  # no disagreement: no evidence of a difference
    with pytest.raises(ValueError):
        mcnemar_p(-1, 2)
