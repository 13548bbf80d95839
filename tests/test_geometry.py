"""The shared geometry: camera projection, transforms, poses from point pairs, berry checks."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stbtools.errors import InputError
from stbtools.geometry import check_berry_cloud, pose_from_pairs, transform_points
from stbtools.types import Camera

CAMERA = Camera(640, 480, 612.0, 611.0, 314.0, 238.0)


def test_backproject_then_project_returns_the_pixels():
    rng = np.random.default_rng(0)
    depth = np.where(rng.random((480, 640)) < 0.3, rng.uniform(0.2, 2.0, (480, 640)), 0.0).astype(np.float32)
    pixels = np.flatnonzero(depth > 0)
    points = CAMERA.backproject(depth, pixels)
    np.testing.assert_array_equal(CAMERA.backproject(depth), points)  # default: every pixel with depth
    np.testing.assert_allclose(points[:, 2], depth.ravel()[pixels])
    v, u = np.divmod(pixels, 640)
    np.testing.assert_allclose(CAMERA.project(points), np.column_stack([u, v]), atol=1e-9)
    # the principal point looks straight ahead
    np.testing.assert_allclose(CAMERA.project([[0.0, 0.0, 1.0]]), [[314.0, 238.0]])


def test_transform_points_applies_rotation_then_translation():
    matrix = np.eye(4)
    matrix[:3, :3] = Rotation.from_rotvec([0.0, 0.0, np.pi / 2]).as_matrix()
    matrix[:3, 3] = [1.0, 2.0, 3.0]
    np.testing.assert_allclose(transform_points(matrix, [[1.0, 0.0, 0.0]]), [[1.0, 3.0, 3.0]], atol=1e-12)
    np.testing.assert_allclose(transform_points(matrix[:3], [[0.0, 1.0, 0.0]]), [[0.0, 2.0, 3.0]], atol=1e-12)


def test_pose_from_pairs_is_exact_with_scale_and_refuses_collinear_points():
    rng = np.random.default_rng(1)
    rotation = Rotation.from_rotvec([0.3, -0.2, 1.0]).as_matrix()
    a = rng.normal(scale=0.01, size=(5, 3))
    b = 1.1 * a @ rotation.T + [0.01, -0.02, 0.35]
    pose = pose_from_pairs(a, b, with_scale=True)
    np.testing.assert_allclose(pose[:3, :3], 1.1 * rotation, atol=1e-12)
    np.testing.assert_allclose(pose[:3, 3], [0.01, -0.02, 0.35], atol=1e-12)
    np.testing.assert_allclose(pose_from_pairs(a, a @ rotation.T)[:3, :3], rotation, atol=1e-12)
    line = np.outer(np.linspace(0, 0.02, 4), [1.0, 0.5, 0.0])
    with pytest.raises(InputError, match="collinear"):
        pose_from_pairs(line, line + [0, 0, 0.3])


@pytest.mark.parametrize(
    ("points", "message"),
    [
        (np.zeros((5, 3)), "at least 10 are needed"),
        (np.zeros((20, 2)), "expected \\(n, 3\\)"),
        (np.full((20, 3), np.nan), "NaN or infinite"),
        (np.linspace(0, 1e-3, 60).reshape(20, 3), "spans only"),
        (np.linspace(0, 30, 60).reshape(20, 3), "is it in millimetres"),
    ],
)
def test_berry_clouds_out_of_bounds_are_refused(points, message):
    with pytest.raises(InputError, match=message):
        check_berry_cloud(points, "x.ply")
