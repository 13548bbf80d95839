"""Registered views of a synthetic scene (`synth scenes --views N`): poses in the arm's base frame
that agree with what each view measures."""

from __future__ import annotations

import numpy as np
import pytest

from stbtools.geometry import transform_points
from stbtools.io.frames import read_camera, read_frame
from stbtools.io.frames_index import read_frames_index
from stbtools.io.masks import open_masks
from stbtools.io.truth import read_synth_truth
from stbtools.synth.dataset import SynthConfig, synthesize_folder
from stbtools.synth.scene import SceneConfig
from stbtools.synth.views import SHOULDER_M, WRIST_CAMERA_REACH_M

pytest.importorskip("pxr")
pytest.importorskip("coal")


@pytest.fixture(scope="module")
def views(tmp_path_factory):
    out = tmp_path_factory.mktemp("views")
    config = SynthConfig(count=1, seed=4, views=3, scene=SceneConfig(layout="cluster", berries=(6, 6)))
    synthesize_folder(out, config)
    return out


def _base_points(frames, frame_id, camera_to_base, berry):
    """Base-frame points of ``berry``'s measured pixels in one view, and their (u, v)."""
    camera = read_camera(frames / "camera.json")
    frame = read_frame(frames, frame_id, camera)
    ids = open_masks(frames / "masks").read(frame_id, f"{frame_id}.png", frame.depth.shape)
    mask = next(d.mask for d in ids if d.id == berry)
    depth_m = frame.depth / camera.depth_scale
    pixels = np.flatnonzero(mask & (depth_m > 0))
    return transform_points(camera_to_base, camera.backproject(depth_m, pixels)), camera, depth_m, mask


def _agreement(frames, view0, view1, pose0, pose1, berry, tolerance_m=0.003):
    """Base points of view 0's pixels of ``berry`` and those view 1 measures at their projection."""
    p, camera, _, _ = _base_points(frames, view0, pose0, berry)
    _, _, depth1, mask1 = _base_points(frames, view1, pose1, berry)
    in1 = transform_points(np.linalg.inv(pose1), p)
    u, v = np.rint(camera.project(in1)).astype(int).T
    inside = (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
    u, v, p, in1 = u[inside], v[inside], p[inside], in1[inside]
    # Seen in view 1 too: the same berry's pixel, measured within tolerance_m of where view 0 puts it.
    both = mask1[v, u] & (depth1[v, u] > 0) & (np.abs(depth1[v, u] - in1[:, 2]) < tolerance_m)
    q = transform_points(pose1, camera.backproject(depth1, v[both] * camera.width + u[both]))
    return p[both], q


def test_views_are_written_with_their_poses_in_the_index_and_the_truth(views):
    index = read_frames_index(views / "frames" / "frames.json")
    assert [(f.id, f.scene) for f in index.frames] == [("000000", "000000"), ("000000_v1", "000000"),
                                                       ("000000_v2", "000000")]  # fmt: skip
    truth = read_synth_truth(views / "truth" / "000000.json")
    assert [f for f, _ in truth.views] == ["000000", "000000_v1", "000000_v2"]
    for record, (_, pose) in zip(index.frames, truth.views):
        assert np.allclose(np.array(record.camera_to_base), pose)
        # Within the wrist camera's reach, and another pose than view 0's for the others.
        assert np.linalg.norm(pose[:3, 3] - SHOULDER_M) <= WRIST_CAMERA_REACH_M
    assert np.allclose(truth.views[0][1], truth.camera_to_base)
    centres = np.array([pose[:3, 3] for _, pose in truth.views])
    assert np.linalg.norm(centres[1] - centres[0]) > 0.1 and np.linalg.norm(centres[2] - centres[1]) > 0.2


def test_a_point_seen_in_two_views_maps_to_the_same_base_point(views):
    truth = read_synth_truth(views / "truth" / "000000.json")
    frames = views / "frames"
    (id0, pose0), (id1, pose1), (_, pose2) = truth.views
    agreed, wrong = [], []
    for berry in truth.labels:
        try:
            p, q = _agreement(frames, id0, id1, pose0, pose1, berry)
            a, b = _agreement(frames, id0, id1, pose0, pose2, berry, tolerance_m=np.inf)
            wrong.append(np.linalg.norm(a - b, axis=1))
        except StopIteration:  # not seen in one of the views
            continue
        agreed.append(np.linalg.norm(p - q, axis=1))
    distance = np.concatenate(agreed)
    assert len(distance) > 500
    # Depth noise at 0.3-0.45 m (~0.3 mm and 1 mm steps) and half a pixel (~0.3 mm) each way.
    assert np.median(distance) < 0.0015
    # With view 2's pose for view 1, the berries' pixels that land on each other are far apart.
    assert np.median(np.concatenate(wrong)) > 0.004


def test_pairs_of_fused_views_hold_more_of_the_berry_on_its_true_surface(views, tmp_path):
    from stbtools.io.clouds import read_pair
    from stbtools.metrics import nearest_distances
    from stbtools.synth.dataset import DatasetConfig

    fused = tmp_path / "fused"
    config = SynthConfig(count=1, seed=4, views=3, scene=SceneConfig(layout="cluster", berries=(6, 6)),
                         dataset=DatasetConfig(pair_views=3))  # fmt: skip
    synthesize_folder(fused, config)
    one_view = {p.name: read_pair(p) for p in views.glob("pairs/*/*.npz")}
    three = {p.name: read_pair(p) for p in fused.glob("pairs/*/*.npz")}
    assert one_view and set(one_view) <= set(three)  # more points seen: no berry loses its pair
    for name, pair in three.items():
        # In view 0's frame, on the berry's true surface, and covering more of it than view 0 alone.
        assert np.median(nearest_distances(pair.partial, pair.complete)[0]) < 0.0015
        covered = (nearest_distances(pair.complete, pair.partial)[0] < 0.003).mean()
        if name in one_view:
            np.testing.assert_array_equal(pair.complete, one_view[name].complete)
            assert covered > (nearest_distances(pair.complete, one_view[name].partial)[0] < 0.003).mean()


def test_more_pair_views_than_views_are_refused():
    from stbtools.errors import ConfigError
    from stbtools.synth.dataset import DatasetConfig

    with pytest.raises(ConfigError, match=r"pair_views \(3\) must be at most views \(2\)"):
        SynthConfig(views=2, dataset=DatasetConfig(pair_views=3))
