"""Synthetic partial clouds of a template at a known pose, as a simulated D435i sees them behind a
leaf: the known-answer fixtures of the aligner, the annotation stage and the template completion."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal, NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation

from stbtools.align import Template, load_template
from stbtools.batch import Outcome, OutputFolder, Sample, run_batch
from stbtools.config import Range, check_config, to_dict
from stbtools.data import template_path
from stbtools.geometry import hull_surface_points, transform_points
from stbtools.io.clouds import CompletionPair, write_pair
from stbtools.segment import remove_outliers
from stbtools.synth.ellipsoids import D435I_COLOUR_640
from stbtools.synth.sensor import SensorConfig, simulate_depth
from stbtools.types import Camera


def synthetic_partial(
    template: Template,
    pose: np.ndarray,
    visible_fraction: float,
    seed: int,
    camera: Camera = D435I_COLOUR_640,
    points: int = 512,
    sensor: SensorConfig = SensorConfig(),
) -> np.ndarray:
    """A partial cloud of the template seen by a simulated D435i, for checking the aligner.

    The template's convex hull is sampled densely and z-buffered into the camera image at ``pose``;
    a leaf (a half-plane 30 mm in front, at a seeded angle) hides the berry until only
    ``visible_fraction`` of its whole surface is seen (unoccluded, :func:`seen_share` is); :func:`stbtools.synth.sensor.simulate_depth` adds disparity noise,
    quantisation, flying pixels at the leaf's edge and holes; the berry's pixels are back-projected
    filtered as the published clouds were (median + 3 MAD of the distance to the centroid) and
    ``points`` of them kept (seeded).

    Parameters
    ----------
    template : the shape, metres.
    pose : (4, 4) template-to-camera transform (the known answer).
    visible_fraction : share of the template's whole surface left visible, in (0, 1]; values above
        what one view sees leave the berry unoccluded.
    seed : the only source of randomness.

    Returns
    -------
    (k, 3) float64 metres, camera frame, k <= ``points``.
    """
    rng = np.random.default_rng(seed)
    view = _surface_view(template, pose, rng, camera)
    cam, col, row, seen, depth = view.cam, view.col, view.row, view.seen, view.depth
    berry = depth < view.wall
    # A leaf edge across the image hides what is beyond a seeded line until ``visible_fraction``
    # of the whole surface remains.
    angle = rng.uniform(0, 2 * np.pi)
    direction = np.array([np.cos(angle), np.sin(angle)])
    keep = min(1.0, max(visible_fraction, 1e-3) / max(seen.mean(), 1e-9))
    cut = np.quantile(np.c_[col[seen], row[seen]] @ direction, keep) if keep < 1 else np.inf
    yy, xx = np.mgrid[: camera.height, : camera.width]
    hidden = xx * direction[0] + yy * direction[1] > cut
    depth = np.where(hidden, float(cam[:, 2].min()) - 0.03, depth)
    berry &= ~hidden
    raw = simulate_depth(depth, camera, rng, sensor).astype(np.float64) * sensor.depth_unit_m
    cloud = camera.backproject(raw, np.flatnonzero(berry & (raw > 0)))
    cloud = cloud[remove_outliers(cloud)]  # the published per-instance filter (median + 3 MAD)
    if len(cloud) > points:
        cloud = cloud[np.sort(rng.choice(len(cloud), points, replace=False))]
    return cloud


class _SurfaceView(NamedTuple):
    cam: np.ndarray  # (n, 3) surface samples, camera frame
    col: np.ndarray  # (n,) their pixel columns
    row: np.ndarray  # (n,) and rows
    seen: np.ndarray  # (n,) bool: the samples that win the z-buffer
    depth: np.ndarray  # (h, w) z-buffer, ``wall`` where no sample lands
    wall: float


def _surface_view(template: Template, pose: np.ndarray, rng: np.random.Generator, camera: Camera) -> _SurfaceView:
    """The template's convex hull sampled densely (60,000 area-weighted points, seeded) and
    z-buffered into ``camera`` at ``pose``."""
    cam = transform_points(pose, hull_surface_points(template.points, 60000, rng))
    col, row = np.rint(camera.project(cam)).astype(int).T
    inside = (col >= 0) & (col < camera.width) & (row >= 0) & (row < camera.height) & (cam[:, 2] > 0)
    wall = float(cam[:, 2].max() + 0.3)
    depth = np.full((camera.height, camera.width), wall)
    np.minimum.at(depth, (row[inside], col[inside]), cam[inside, 2])
    seen = inside.copy()
    seen[inside] = cam[inside, 2] <= depth[row[inside], col[inside]] + 5e-4
    return _SurfaceView(cam, col, row, seen, depth, wall)


def seen_share(template: Template, pose: np.ndarray, seed: int, camera: Camera = D435I_COLOUR_640) -> float:
    """The share of the template's surface that :func:`synthetic_partial` with the same ``seed``
    finds visible before its leaf (about 0.23 to 0.31 for the published template): a leaf that
    hides a share ``c`` of what the camera sees is ``visible_fraction = seen_share * (1 - c)``."""
    return float(_surface_view(template, pose, np.random.default_rng(seed), camera).seen.mean())


def hanging_pose(rng: np.random.Generator, tilt_rad: float = 0.25) -> np.ndarray:
    """(4, 4) template-to-camera pose of a hanging berry: calyx end (template +y) up (camera -y),
    tilted by normal(0, ``tilt_rad``) Euler angles as :func:`stbtools.synth.ellipsoids.berry_scene`
    tilts its berries, 0.30 to 0.45 m in front of the camera."""
    rotation = Rotation.from_euler("xyz", rng.normal(0, tilt_rad, 3)) * Rotation.from_rotvec([np.pi, 0, 0])
    pose = np.eye(4)
    pose[:3, :3] = rotation.as_matrix()
    pose[:3, 3] = [rng.uniform(-0.05, 0.05), rng.uniform(-0.04, 0.04), rng.uniform(0.30, 0.45)]
    return pose


def label_spin(pose: np.ndarray, template: Template, rng: np.random.Generator) -> np.ndarray:
    """``pose`` turned about the template's long axis (y, through its centroid) by +-90 degrees
    (sd 15): the spin every real label of the published ``train/`` has (``hanging_pose``'s is about
    90 degrees from all of them)."""
    angle = np.radians(rng.choice([-90.0, 90.0]) + rng.normal(0, 15))
    c = template.points.mean(0)
    spin = np.eye(4)
    spin[:3, :3] = Rotation.from_rotvec([0, angle, 0]).as_matrix()
    spin[:3, 3] = c - spin[:3, :3] @ c
    return pose @ spin


Spin = Literal["hanging", "label", "mixed"]


def exact_truth_pair(
    template: Template,
    seed: int,
    index: int,
    spin: Spin = "hanging",
    leaf_max: float = 0.4,
    sensor: SensorConfig = SensorConfig(),
) -> tuple[CompletionPair, float]:
    """Pair ``index`` of the exact-truth set ``seed``: the template at :func:`hanging_pose` (turned
    by :func:`label_spin` with ``spin`` 'label', or on odd indices with 'mixed') behind a leaf that
    hides a share ``c ~ U(0, leaf_max)`` of what the camera sees, seen by ``sensor``, and the
    template at that pose as its truth. Returns the pair (``transform`` the pose) and ``c``."""
    rng = np.random.default_rng([seed, index])
    pose = hanging_pose(rng)
    if spin == "label" or (spin == "mixed" and index % 2):
        pose = label_spin(pose, template, rng)
    cover = float(rng.uniform(0, leaf_max))
    noise_seed = int(rng.integers(1 << 31))
    visible = seen_share(template, pose, noise_seed) * (1 - cover) if cover > 0 else 1.0
    partial = synthetic_partial(template, pose, visible, noise_seed, sensor=sensor)
    return CompletionPair(partial, transform_points(pose, template.points), pose), cover


@dataclass(frozen=True)
class PartialsConfig:
    """The `synth partials` stage: exact-truth completion pairs of one template shape."""

    template: str = "default"
    """The berry's shape: a template file (points or mesh, metres) or a shipped template's name;
    its points are the truth."""
    count: Annotated[int, Range(1, 1_000_000)] = 64
    """Pairs to write."""
    seed: int = 0
    """Seed of the set: pair k draws from (seed, k), so a pair does not depend on the count."""
    spin: Spin = "mixed"
    """The berry's turn about its long axis: 'hanging' (as ``hanging_pose`` draws it), 'label'
    (as the published real labels have it) or 'mixed' (alternately)."""
    leaf_max: Annotated[float, Range(0, 1, open_high=True)] = 0.4
    """Largest share of what the camera sees that the leaf hides (drawn uniformly from 0 to this)."""
    sensor: SensorConfig = SensorConfig()
    """The simulated D435i's artefacts (``--flying-pixel-fraction 0``: pairs without the flying
    pixels at the leaf's edge)."""

    def __post_init__(self) -> None:
        check_config(self)


def partials_folder(
    out: str | Path,
    config: PartialsConfig = PartialsConfig(),
    *,
    overwrite: bool = False,
    on_outcome: Callable[[Outcome], None] | None = None,
) -> list[Outcome]:
    """Write ``config.count`` exact-truth pairs, ``out/partial_<k>.npz`` in the published format
    (``src_pcd``, ``model_pcd_transformed``, ``transform_gt``): the input of ``complete``,
    ``annotate`` and ``train``. Resumes like every batch."""
    template = load_template(config.template)
    output = OutputFolder(out, "synth-partials", to_dict(config), overwrite, inputs=(template_path(config.template),))
    index = {f"partial_{k:05d}": k for k in range(config.count)}

    def process(sample: Sample) -> list[str]:
        pair, _ = exact_truth_pair(template, config.seed, index[sample.id], config.spin, config.leaf_max, config.sensor)
        write_pair(output.root / f"{sample.id}.npz", pair)
        return [f"{sample.id}.npz"]

    return run_batch([Sample(name, ()) for name in index], process, output, on_outcome)
