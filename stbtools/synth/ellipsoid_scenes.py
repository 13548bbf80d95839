"""Scenes of ellipsoid berries, whose truth is exact: dense clusters (``stbtools synth clusters``),
frames folders of hanging berries behind leaves (:func:`write_frames`, the tests' fixtures), and
what a camera sees of such a scene: the exact surface (:func:`visible_points`), or the D435i's
frame and the true masks (:func:`sensed_view`) for the one perception path
(:func:`stbtools.segment.perceive`)."""

from __future__ import annotations

import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
from scipy.spatial.transform import Rotation

from stbtools.batch import Outcome, OutputFolder, Sample, run_batch
from stbtools.config import Range, check_config, to_dict
from stbtools.io.clouds import write_ply
from stbtools.io.frames import CAMERA_FILE, write_camera, write_frame
from stbtools.io.masks import write_id_masks
from stbtools.io.scene import write_scene
from stbtools.io.truth import TRUTH_FILE, TruthScene, write_truth
from stbtools.segment import SegmentConfig, kept_cloud, perceive
from stbtools.synth.ellipsoids import D435I_COLOUR_640, SyntheticFrame, berry_scene, render_ellipsoids
from stbtools.synth.sensor import SensorConfig, simulate_depth
from stbtools.types import Camera, Cloud, Ellipsoid, Frame, Instance, as_ripeness

# Visible pixels a berry needs to count as detected (of a 640x480 frame: a berry 0.4 m away covers
# about 1,700).
MIN_PIXELS = 30


def cluster_scene(
    seed: int,
    name: str = "cluster",
    berries: int = 6,
    ripe_fraction: float = 0.6,
    gap_m: tuple[float, float] = (0.004, 0.02),
) -> TruthScene:
    """A dense cluster: ``berries`` ellipsoids 25 to 35 mm wide, long axis near vertical, each
    placed next to one already there with a surface gap drawn from ``gap_m`` (metres), around a
    point 0.35 to 0.45 m in front of the camera."""
    rng = np.random.default_rng(seed)
    centre = np.array([rng.uniform(-0.04, 0.04), rng.uniform(-0.03, 0.03), rng.uniform(0.35, 0.45)])
    placed: list[Ellipsoid] = []
    while len(placed) < berries:
        width = rng.uniform(0.025, 0.035)
        axes = np.array([width / 2, width / 2 * rng.uniform(1.1, 1.3), width / 2 * rng.uniform(0.95, 1.05)])
        rotation = Rotation.from_euler("xyz", rng.normal(0.0, 0.2, 3)).as_matrix()
        kind = "ripe" if rng.random() < ripe_fraction else "unripe"
        if not placed:
            placed.append(Ellipsoid(centre, axes, rotation, kind))
            continue
        anchor = placed[rng.integers(len(placed))]
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        spacing = anchor.semi_axes_m.max() + axes.max() + rng.uniform(*gap_m)
        candidate = Ellipsoid(anchor.centre_m + spacing * direction, axes, rotation, kind)
        if all(
            np.linalg.norm(candidate.centre_m - p.centre_m) >= p.semi_axes_m.max() + axes.max() + gap_m[0]
            for p in placed
        ):
            placed.append(candidate)
    return TruthScene(name, placed, list(range(1, berries + 1)), D435I_COLOUR_640)


@dataclass(frozen=True)
class ClustersConfig:
    """The `synth clusters` stage: dense clusters of ellipsoid berries with exact truth."""

    count: Annotated[int, Range(1, 1_000_000)] = 20
    """Scenes to write."""
    berries: Annotated[int, Range(1, 100)] = 6
    """Berries per cluster."""
    seed: int = 0
    """Seed of the first scene; scene k uses seed + k."""
    min_pixels: int = MIN_PIXELS
    """Visible pixels a berry needs to be detected (and get a partial cloud)."""

    def __post_init__(self) -> None:
        check_config(self)


def clusters_folder(
    out: str | Path,
    config: ClustersConfig = ClustersConfig(),
    *,
    overwrite: bool = False,
    on_outcome: Callable[[Outcome], None] | None = None,
) -> list[Outcome]:
    """Write ``config.count`` cluster scenes, ``out/<scene>/``: ``truth.json``, the sensed partial
    clouds ``partial/<id>.ply`` of the berries seen in at least ``min_pixels`` pixels and
    ``scene.json`` listing them (the plan stage's input). Resumes like every batch."""
    output = OutputFolder(out, "synth-clusters", to_dict(config), overwrite)
    index = {f"cluster_{k:03d}": k for k in range(config.count)}

    def process(sample: Sample) -> list[str]:
        truth = cluster_scene(config.seed + index[sample.id], sample.id, config.berries)
        folder = output.root / sample.id
        records, written = [], []
        perceived = perceive(*sensed_view(truth), SegmentConfig(min_mask_pixels=config.min_pixels))
        for berry in perceived.instances:
            berry_id, name = berry.id, f"partial/{berry.id:03d}.ply"
            write_ply(folder / name, Cloud(kept_cloud(berry).points))
            label = truth.berries[truth.ids.index(berry_id)].kind
            records.append({"id": berry_id, "label": label, "cloud": name})
            written.append(f"{sample.id}/{name}")
        write_scene(folder / "scene.json", records)
        write_truth(folder / TRUTH_FILE, truth)
        return [*written, f"{sample.id}/scene.json", f"{sample.id}/{TRUTH_FILE}"]

    return run_batch([Sample(name, ()) for name in index], process, output, on_outcome)


def visible_points(truth: TruthScene, min_pixels: int) -> dict[int, np.ndarray]:
    """The exact ray-cast surface points (n, 3) of each berry seen in at least ``min_pixels``
    pixels, by id, camera frame; no sensor. :func:`sensed_view` is what a camera gives."""
    depth, index, _ = _render(truth)
    seen = [k for k in range(len(truth.berries)) if np.sum(index == k) >= min_pixels]
    pixels = np.flatnonzero(index >= 0)
    points = _camera(truth).backproject(depth, pixels)
    owner = index.ravel()[pixels]
    return {truth.ids[k]: points[owner == k] for k in seen}


def sensed_view(truth: TruthScene) -> tuple[Frame, list[Instance]]:
    """The frame a D435i gives of the scene (disparity noise, 1 mm steps, flying pixels at edges,
    holes at grazing angles, the projector shadow; seeded by the scene's name) and a detection for
    every berry in view with its true mask: what :func:`stbtools.segment.perceive` takes."""
    cam = _camera(truth)
    depth, index, cosine = _render(truth)
    rng = np.random.default_rng(zlib.crc32(truth.name.encode()))
    raw = simulate_depth(depth, cam, rng, SensorConfig(), incidence_cos=cosine)
    frame = Frame(truth.name, np.zeros((cam.height, cam.width, 3), np.uint8), raw, cam)
    in_view = [k for k in range(len(truth.berries)) if (index == k).any()]
    return frame, [Instance(truth.ids[k], as_ripeness(truth.berries[k].kind), 1.0, index == k) for k in in_view]


def _camera(truth: TruthScene) -> Camera:
    return truth.camera or D435I_COLOUR_640


def _render(truth: TruthScene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    far = max(b.centre_m[2] for b in truth.berries) + 1.0
    return render_ellipsoids(truth.berries, _camera(truth), wall_z_m=far)


TRUTH_FOLDER = "truth"


def write_frames(folder: str | Path, count: int, seed: int, camera: Camera = D435I_COLOUR_640) -> list[SyntheticFrame]:
    """Write ``count`` seeded :func:`berry_scene` frames as a frames folder, with their instance
    masks (``masks/``, instance-id PNGs as a detector would give) and their berries
    (``truth/<frame>.json``, :func:`stbtools.io.truth.write_truth`): the fixtures of the tests."""
    folder = Path(folder)
    write_camera(folder / CAMERA_FILE, camera)
    scenes = []
    for k in range(count):
        scene = berry_scene(seed * 1000 + k, camera, frame_id=f"{k:06d}")
        write_frame(folder, scene.frame)
        ids = list(range(1, len(scene.berries) + 1))
        labels = {i: b.kind for i, b in zip(ids, scene.berries) if (scene.instance_ids == i).any()}
        write_id_masks(folder / "masks", scene.frame.id, scene.instance_ids, labels)
        write_truth(
            folder / TRUTH_FOLDER / f"{scene.frame.id}.json", TruthScene(scene.frame.id, scene.berries, ids, camera)
        )
        scenes.append(scene)
    return scenes
