"""The segment stage on scenes with known berries, and on the published real scans."""

from __future__ import annotations

import numpy as np
import pytest

from stbtools.denoise import denoise_frame
from stbtools.errors import ConfigError, InputError
from stbtools.io.clouds import read_cloud
from stbtools.segment import SegmentConfig, extract_instances, remove_outliers, split_clusters
from stbtools.synth.ellipsoids import D435I_COLOUR_640, D435I_COLOUR_1280, berry_scene
from stbtools.types import Instance


def _truth_detections(scene) -> list[Instance]:
    return [
        Instance(k, b.kind, 0.9, scene.instance_ids == k)
        for k, b in enumerate(scene.berries, 1)
        if (scene.instance_ids == k).any()
    ]


@pytest.mark.parametrize("camera,seeds", [(D435I_COLOUR_640, range(11, 17)), (D435I_COLOUR_1280, range(17, 19))])
def test_each_instance_holds_only_its_own_berry(camera, seeds):
    """Known berries, D435i noise, flying pixels at depth edges, leaves in front, a wall behind."""
    kept = []
    for seed in seeds:
        scene = berry_scene(seed, camera)
        # A berry's measured pixels: those whose raw depth is within 3 mm of its true surface.
        measured = np.abs(scene.frame.depth_m() - scene.true_depth_m) < 0.003
        detections = _truth_detections(scene)
        result = extract_instances(denoise_frame(scene.frame), detections)
        for dropped in result.dropped:  # only slivers may go, and only for having too few points
            assert ((scene.instance_ids == dropped.id) & measured).sum() < 300 and "fewer than" in dropped.reason
        assert len(result.instances) + len(result.dropped) == len(detections)
        for inst in result.instances:
            berry = scene.berries[inst.id - 1]
            assert inst.label == berry.kind
            error_mm = berry.surface_distance(inst.cloud.points) * 1000
            assert error_mm.max() < 3.0, f"seed {seed} berry {inst.id}: a point {error_mm.max():.1f} mm off"
            on_berry = int(((scene.instance_ids == inst.id) & measured).sum())
            kept.append(len(inst.cloud) / on_berry)
            # Slivers between occluders are all rim; a berry with an interior keeps most of it.
            if on_berry >= 300:
                assert kept[-1] >= 0.7, f"seed {seed} berry {inst.id}: kept {len(inst.cloud)} of {on_berry}"
    assert np.median(kept) >= 0.9


def test_without_the_filter_flying_pixels_stay():
    """The same scenes through no filter and no erosion do hold far points: the test above can fail."""
    scene = berry_scene(11)
    raw = extract_instances(
        denoise_frame(scene.frame),
        _truth_detections(scene),
        SegmentConfig(outlier="none", mask_erosion_px=0, depth_edge_m=0),
    )
    worst = max(scene.berries[i.id - 1].surface_distance(i.cloud.points).max() for i in raw.instances)
    assert worst > 0.005


@pytest.mark.parametrize("method", ["mad", "statistical", "radius"])
def test_outlier_filters_remove_far_points_and_keep_the_berry(method):
    rng = np.random.default_rng(0)
    direction = rng.normal(size=(2000, 3))
    berry = 0.015 * direction / np.linalg.norm(direction, axis=1, keepdims=True) + [0, 0, 0.4]
    far = rng.uniform(-0.1, 0.1, (20, 3)) + [0, 0, 0.7]
    keep = remove_outliers(np.vstack([berry, far]), SegmentConfig(outlier=method, radius_m=0.004))
    assert not keep[2000:].any()
    assert keep[:2000].mean() > 0.95


def test_low_scores_and_tiny_masks_are_dropped_with_reasons():
    scene = berry_scene(11)
    denoised = denoise_frame(scene.frame)
    tiny = np.zeros_like(scene.instance_ids, bool)
    tiny[np.argwhere(scene.instance_ids == 1)[0][0], np.argwhere(scene.instance_ids == 1)[0][1]] = True
    detections = [Instance(1, "ripe", 0.2, scene.instance_ids == 1), Instance(2, "ripe", 0.9, tiny)]
    result = extract_instances(denoised, detections)
    assert not result.instances
    assert "score 0.20 below 0.5" in result.dropped[0].reason
    assert "fewer than 30" in result.dropped[1].reason


def test_mask_of_the_wrong_size_is_refused():
    scene = berry_scene(11)
    with pytest.raises(InputError, match="mask of instance 4 is 320x240, the frame is 640x480"):
        extract_instances(denoise_frame(scene.frame), [Instance(4, "ripe", 1.0, np.ones((240, 320), bool))])
    with pytest.raises(ConfigError):
        SegmentConfig(outlier="median")


def test_real_scans_become_berry_sized_clouds(seed_data):
    """The published masked scans stretch over hundreds of mm (flying pixels, background, zero-depth
    points); after range, clustering, merging and the fragment rules every cloud is berry-sized,
    and every piece left out says why. 87 clouds before the fragment rules, 73 after."""
    stretched, berries = 0, 0
    for path in sorted((seed_data / "real-scans").glob("*.ply")):
        points = read_cloud(path).points
        stretched += np.ptp(points, axis=0).max() > 0.3
        points = points[(points[:, 2] > 0.1) & (points[:, 2] < 2.0)]
        clusters, dropped = split_clusters(points)
        assert 2 <= len(clusters) <= 8, path.name
        sizes = [np.ptp(points[c], axis=0).max() for c in clusters]
        assert max(sizes) < 0.05, f"{path.name}: a cloud {max(sizes) * 1000:.0f} mm across"
        assert len(clusters[0]) > 300 and all(reason for _, reason in dropped)
        berries += len(clusters)
    assert stretched >= 12  # the input really was stretched
    assert berries == 73


def _cap(centre, radius, rng, n=800, facing=(0.0, 0.0, -1.0)) -> np.ndarray:
    """Points on the half of a sphere that faces ``facing`` (the camera side)."""
    v = rng.normal(size=(4 * n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return centre + radius * v[v @ np.array(facing) > 0][:n]


def test_fragments_are_dropped_with_a_reason_and_torn_berries_merged():
    rng = np.random.default_rng(4)
    whole = _cap(np.array([0.0, 0.0, 0.5]), 0.015, rng)
    torn = _cap(np.array([0.05, 0.0, 0.5]), 0.015, rng)
    torn = torn[np.abs(torn[:, 0] - 0.05) > 0.002]  # a stem in front leaves a 4 mm gap across it
    sheet = np.column_stack([rng.uniform(-0.1, -0.07, 400), rng.uniform(0, 0.03, 400), np.full(400, 0.55)])
    sheet[:, 2] += rng.normal(0, 0.0003, 400)  # flying pixels in a plane: a 30 mm flat sheet
    specks = np.array([[0.0, 0.1, 0.5], [0.02, 0.1, 0.5], [0.04, 0.1, 0.5]]) + rng.normal(0, 1e-4, (3, 3))
    crumb = _cap(np.array([0.0, -0.08, 0.5]), 0.004, rng, n=60)  # 8 mm across: too small
    points = np.concatenate([whole, torn, sheet, specks, crumb])
    clusters, dropped = split_clusters(points)
    assert sorted(len(c) for c in clusters) == sorted([len(whole), len(torn)])  # the torn halves are one
    reasons = [reason for _, reason in dropped]
    assert len(reasons) == 3 and reasons[0].startswith("flat") and "too small for a berry" in reasons[1], reasons
    assert reasons[2] == "3 specks of fewer than 30 points each"
    # Two berries side by side, 5 mm apart, stay two: together they are more than a berry across.
    pair = np.concatenate([_cap(np.array([0.0, 0.0, 0.5]), 0.016, rng), _cap(np.array([0.037, 0.0, 0.5]), 0.016, rng)])
    assert len(split_clusters(pair)[0]) == 2
