"""Unknown space (stbtools.plan.unknown): a berry behind a leaf is unknown, and the plan keeps out."""

from __future__ import annotations

import numpy as np
import pytest

from stbtools.geometry import transform_points
from stbtools.plan.occupancy import voxel_keys
from stbtools.plan.robot import DEFAULT_CAMERA_TO_BASE
from stbtools.plan.unknown import UnknownConfig, unknown_obstacle, unknown_region, unknown_voxels
from stbtools.plan.world import SensedView
from stbtools.synth.ellipsoids import D435I_COLOUR_640

pytest.importorskip("octomap")

TARGET, HIDDEN, RADIUS = np.array([0.0, 0.0, 0.35]), np.array([0.037, 0.0, 0.35]), 0.016


def _depth() -> np.ndarray:
    """(h, w) metres of one view: the target sphere, a leaf square at z 0.31 in front of the hidden
    berry, a wall at 0.6 m; the hidden berry itself is behind the leaf."""
    cam = D435I_COLOUR_640
    u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u, float)], axis=-1)
    depth = np.full(u.shape, 0.6)
    leaf_x, leaf_y = rays[..., 0] * 0.31, rays[..., 1] * 0.31
    depth[(leaf_x > 0.019) & (leaf_x < 0.08) & (np.abs(leaf_y) < 0.04)] = 0.31
    for centre in (TARGET, HIDDEN):  # ray-sphere along unit-z-scaled rays: z of the nearer hit
        a = np.sum(rays**2, axis=-1)
        b = -2 * rays @ centre
        disc = b**2 - 4 * a * (centre @ centre - RADIUS**2)
        z = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
        depth = np.minimum(depth, z)
    return depth


def _sphere(centre: np.ndarray, n: int = 600) -> np.ndarray:
    d = np.random.default_rng(0).normal(size=(n, 3))
    return centre + RADIUS * d / np.linalg.norm(d, axis=1, keepdims=True)


@pytest.fixture(scope="module")
def unseen():
    view = SensedView(_depth(), D435I_COLOUR_640, DEFAULT_CAMERA_TO_BASE)
    target = transform_points(DEFAULT_CAMERA_TO_BASE, _sphere(TARGET))
    return unknown_voxels([view], *unknown_region([target]), UnknownConfig()), target


def test_a_berry_behind_a_leaf_is_unknown_and_the_space_in_front_is_not(unseen):
    keys, target = unseen
    size = UnknownConfig().voxel_size_m
    codes = {tuple(k) for k in keys}
    base = lambda p: tuple(voxel_keys(transform_points(DEFAULT_CAMERA_TO_BASE, p[None]), size)[0])  # noqa: E731
    assert base(HIDDEN) in codes  # behind the leaf: no ray reached it
    assert base(TARGET + [0, 0, -0.03]) not in codes  # between the camera and the target: free
    assert base(np.array([0.05, 0.0, 0.29])) not in codes  # in front of the leaf: free
    # The target's own volume is not an obstacle; the hidden berry stays one.
    obstacle = {tuple(k) for k in unknown_obstacle(keys, target).voxels}
    assert base(TARGET) not in obstacle and base(HIDDEN) in obstacle
