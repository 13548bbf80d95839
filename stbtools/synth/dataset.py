"""Writing synthetic datasets: ``stbtools synth scenes OUT``.

Layout of ``OUT``::

    frames/camera.json, frames/rgb/<frame>.png, frames/depth/<frame>.png   a frames folder
    frames/masks/<frame>.png + .json        instance-id masks (read by `stbtools segment`)
    coco/<frame>.json, coco.json            COCO instance masks (RLE) per scene, and merged
    truth/<frame>.json                      per berry: label, pose, visible fraction, occluders
    pairs/<split>/<frame>_<berry>.npz       published-format completion pairs, split by scene
    scenes/<frame>.usda, .geometry.usdc     the USD stage and its meshes
    dataset.json, manifest.json             seed, config, counts and splits; provenance
    frames/frames.json                      every frame's camera_to_base and the scene it views

With ``views`` above 1, each scene also has frames ``<frame>_v<j>`` (and their masks): registered
views from poses a wrist camera on the Z1 can take (:mod:`stbtools.synth.views`), listed in the
truth file's ``views`` with their ``camera_to_base``. Masks, pairs, COCO and the USD stage are
view 0's; with ``dataset.pair_views`` above 1 each pair's partial is what the first that many
views saw of the berry, fused into view 0's frame as ``stbtools fuse`` fuses (by the true poses).

Each berry's partial cloud is made the way real ones are: the simulated frame and the berries'
true masks go through the one perception path (:func:`stbtools.segment.perceive`: the denoise
stage, the segment stage's extraction and outlier filter, the published defaults), then
farthest-point sampling to ``points``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Annotated

import cv2
import numpy as np

from stbtools.batch import Outcome, OutputFolder, Sample, run_batch
from stbtools.cad import ShapeRanges, read_template
from stbtools.config import FRACTION, Range, check_config, to_dict
from stbtools.data import template_path
from stbtools.errors import ConfigError
from stbtools.fuse import fuse_by_id
from stbtools.geometry import farthest_point_sample, transform_points
from stbtools.io.clouds import CompletionPair, write_pair
from stbtools.io.documents import (
    COCO_FILE,
    COCO_FOLDER,
    DATASET_FILE,
    CocoAnnotation,
    CocoCategory,
    CocoDocument,
    CocoImage,
    CocoRle,
    SynthDataset,
    read_coco,
    write_coco,
    write_synth_dataset,
)
from stbtools.io.frames import CAMERA_FILE, read_camera, write_camera, write_frame
from stbtools.io.frames_index import FRAMES_INDEX, FrameRecord, FramesIndex, pose_rows, write_frames_index
from stbtools.io.masks import write_id_masks
from stbtools.io.truth import read_scene_truth, write_scene_truth
from stbtools.optional import require
from stbtools.segment import kept_cloud, perceive
from stbtools.stage import StageRun
from stbtools.synth.render import Render, render
from stbtools.synth.scene import SceneConfig, SynthScene, check_scene_config, sample_scene
from stbtools.synth.sensor import SensorConfig, simulate_depth
from stbtools.synth.usd import write_stage
from stbtools.synth.views import render_views
from stbtools.types import Frame, Instance, Mesh, Ripeness

SPLITS = ("train", "val", "test")
COCO_CATEGORIES = [CocoCategory(1, "ripe", "strawberry"), CocoCategory(2, "unripe", "strawberry")]


@dataclass(frozen=True)
class DatasetConfig:
    """What is written per berry (defaults: the published pair format)."""

    points: Annotated[int, Range(1, 1_000_000)] = 512
    """Points of each partial cloud (src_pcd), by farthest-point sampling."""
    gt_points: Annotated[int, Range(1, 1_000_000)] = 893
    """Points of each complete ground truth (model_pcd_transformed), sampled evenly on the mesh."""
    surface_sigmas: float = 4.0
    """Partial points whose depth is further than this many noise sigmas (disparity noise and
    quantisation) from the true depth of their pixel are dropped: the flying pixels of a berry's
    rim that the segment filters leave; 0 keeps every point."""
    min_partial_points: Annotated[int, Range(1, None)] = 512
    """Berries with fewer filtered visible points get no pair (recorded in the truth file); 512,
    as every published pair has 512 distinct points, so no partial is padded."""
    pair_views: Annotated[int, Range(1, 16)] = 1
    """Views whose points of a berry make its pair's partial, fused in view 0's frame as
    :func:`stbtools.fuse.fuse_by_id` fuses (voxel-merged, by the true poses); at most ``views``.
    1: view 0 alone, as the published pairs are one view each."""
    train_fraction: Annotated[float, FRACTION] = 0.8
    """Share of scenes whose pairs go to pairs/train."""
    val_fraction: Annotated[float, FRACTION] = 0.1
    """Share of scenes whose pairs go to pairs/val (the rest: pairs/test)."""

    def __post_init__(self) -> None:
        check_config(self)
        if self.train_fraction + self.val_fraction > 1:
            raise ConfigError("train_fraction and val_fraction must add up to at most 1")


def scene_seed(seed: int, index: int) -> int:
    """The seed of scene ``index`` of a dataset: independent of the other scenes, so resumed and
    partial runs give the same scenes."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


def sample_to_count(points: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """(count, 3) of the (n, 3) ``points``: farthest-point sampled when n > count, all of them and
    seeded repeats when n < count (published partials always have 512)."""
    n = len(points)
    if n < count:
        return np.concatenate([points, points[rng.integers(0, n, count - n)]])
    return farthest_point_sample(points, count).copy()


def template_points(mesh: Mesh, count: int) -> np.ndarray:
    """(count, 3) points spread evenly over a template's surface, object coordinates: an
    area-weighted sample (fixed seed, so a template always gives the same points) thinned by
    farthest-point sampling."""
    rng = np.random.default_rng(0)
    v = mesh.vertices[mesh.faces]
    area = np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    face = rng.choice(len(area), size=2 * count, p=area / area.sum())
    a, b = rng.random((2, 2 * count, 1))
    flip = a + b > 1
    a, b = np.where(flip, 1 - a, a), np.where(flip, 1 - b, b)
    dense = v[face, 0] + a * (v[face, 1] - v[face, 0]) + b * (v[face, 2] - v[face, 0])
    return sample_to_count(dense, count, rng)


def coco_image_id(frame_id: str) -> int:
    """A scene's COCO image id: its index + 1, the same in its ``coco/<frame>.json`` and in
    ``coco.json``, so that ids are unique across the dataset and per-scene files merge."""
    return int(frame_id) + 1


def _coco(frame_id: str, ids: np.ndarray, labels: Mapping[int, str], camera, image_id: int) -> CocoDocument:
    """One image's COCO record with an uncompressed RLE mask (column-major runs) per berry."""
    annotations = []
    column_major = ids.T.ravel()  # COCO runs go down the columns; one transpose for every berry
    for k, label in sorted(labels.items()):
        mask = ids == k
        flat = (column_major == k).view(np.int8)
        change = np.flatnonzero(np.diff(flat)) + 1
        bounds = np.concatenate([[0], change, [flat.size]])
        counts = np.diff(bounds).tolist()
        if flat[0]:
            counts = [0] + counts  # COCO runs start with background
        x, y, w, h = cv2.boundingRect(mask.view(np.uint8))
        rle = CocoRle([camera.height, camera.width], counts)
        category = 1 if label == "ripe" else 2
        annotations.append(CocoAnnotation(k, image_id, category, 0, rle, int(mask.sum()), [x, y, w, h]))
    image = CocoImage(image_id, f"{frame_id}.png", camera.width, camera.height)
    return CocoDocument([image], annotations, COCO_CATEGORIES)


def depth_sigma_m(z: np.ndarray, fx: float, sensor: SensorConfig) -> np.ndarray:
    """Standard deviation of measured depth at depth ``z`` (metres): disparity noise
    z^2 s / (f B) and uniform quantisation (step / sqrt 12) together."""
    return np.hypot(z**2 * sensor.subpixel_std_px / (fx * sensor.baseline_m), sensor.depth_unit_m / 12**0.5)


def on_surface(
    points: np.ndarray, ideal_depth_m: np.ndarray, camera, sensor: SensorConfig, sigmas: float
) -> np.ndarray:
    """(n,) bool: back-projected (n, 3) points whose depth is within ``sigmas`` noise sigmas of the
    true depth of the pixel they came from."""
    u, v = np.rint(camera.project(points)).astype(np.intp).T
    return np.abs(points[:, 2] - ideal_depth_m[v, u]) <= sigmas * depth_sigma_m(points[:, 2], camera.fx, sensor)


def _silhouette(berry_mesh: Mesh, camera) -> np.ndarray:
    """(h, w) bool: the pixels the berry would cover with nothing in front (the convex hull of its
    projected vertices; the fruit is convex but for its dimples)."""
    hull = cv2.convexHull(np.rint(camera.project(berry_mesh.vertices) * 16).astype(np.int32))
    mask = np.zeros((camera.height, camera.width), np.uint8)
    cv2.fillConvexPoly(mask, hull, 1, lineType=cv2.LINE_8, shift=4)
    return mask.view(bool)


def make_scene(
    frame_id: str,
    seed: int,
    config: SceneConfig,
    shapes: ShapeRanges,
    sensor: SensorConfig,
    template: Mesh | None = None,
) -> tuple[SynthScene, Render, Frame]:
    """Sample, render and sense one scene: the scene, its ideal render and the frame a D435i gives."""
    rng = np.random.default_rng(seed)
    scene = sample_scene(int(rng.integers(2**63)), config, shapes, template)
    ideal = render(scene, rng)
    depth = simulate_depth(ideal.depth_m, scene.camera, rng, sensor, incidence_cos=ideal.cosine)
    return scene, ideal, Frame(frame_id, ideal.rgb, depth, scene.camera)


def write_synth_scene(
    root: Path,
    frame_id: str,
    seed: int,
    split: str,
    scene: SynthScene,
    ideal: Render,
    frame: Frame,
    config: DatasetConfig,
    sensor: SensorConfig,
    views: list[tuple[SynthScene, Render, Frame]] | None = None,
) -> list[str]:
    """Write every output of one scene under ``root`` (``views``: its further views, see
    :func:`~stbtools.synth.views.render_views`); returns the paths written, relative to it."""
    rng = np.random.default_rng([seed, 1])
    camera = scene.camera
    labels = visible_labels(scene, ideal)
    written = []
    views = views or []
    for seen, render_j, frame_j in [(scene, ideal, frame), *views]:
        written += _write_view(root, seen, render_j, frame_j)
    paired = [(scene, ideal, frame), *views][: config.pair_views]
    to_view0 = [np.eye(4)] + [np.linalg.inv(_mount(scene)) @ _mount(v) for v, _, _ in paired[1:]]
    berry_points, _ = fuse_by_id([_berry_points(*view, config, sensor) for view in paired], to_view0)
    records = []
    for berry in scene.berries:
        silhouette = _silhouette(scene.objects[berry.id - 1].mesh, camera)
        seen = ideal.instance_ids == berry.id
        in_front = ideal.object_index[silhouette & ~seen]
        occluders = []
        for index, px in zip(*np.unique(in_front[in_front >= 0], return_counts=True)):
            obj = scene.objects[index]
            if obj.kind != "background":
                occluders.append({"object": int(index), "kind": obj.kind, "berry": obj.berry, "pixels": int(px)})
        points = berry_points.get(berry.id, np.zeros((0, 3)))
        record = {
            "id": berry.id,
            "label": berry.label,
            "colour": berry.colour,
            "pose": berry.pose.tolist(),
            "shape": None if berry.shape is None else asdict(berry.shape),
            "silhouette_pixels": int(silhouette.sum()),
            "visible_pixels": int(seen.sum()),
            "visible_fraction": float(seen.sum() / max(silhouette.sum(), 1)),
            "points": len(points),
            "occluders": occluders,
            "pair": None,
        }
        if len(points) >= config.min_partial_points:
            name = f"pairs/{split}/{frame_id}_{berry.id:03d}.npz"
            partial = sample_to_count(points, config.points, rng)
            gt = template_points(berry.template, config.gt_points)
            write_pair(root / name, CompletionPair(partial, transform_points(berry.pose, gt), berry.pose))
            record["pair"] = name
            written.append(name)
        records.append(record)
    write_coco(
        root / COCO_FOLDER / f"{frame_id}.json",
        _coco(frame_id, ideal.instance_ids, labels, camera, coco_image_id(frame_id)),
    )
    write_stage(root / "scenes" / f"{frame_id}.usda", scene, frame_id)
    write_scene_truth(
        root / "truth" / f"{frame_id}.json",
        {
            "frame": frame_id,
            "seed": seed,
            "split": split,
            "camera": camera.to_dict(),
            "world_from_camera": scene.world_from_camera.tolist(),
            **mount_record(scene),
            "berries": records,
            **({"views": _view_records([(scene, frame), *((v, f) for v, _, f in views)])} if views else {}),
        },
    )
    return written + [
        f"{COCO_FOLDER}/{frame_id}.json",
        f"scenes/{frame_id}.geometry.usdc",
        f"scenes/{frame_id}.usda",
        f"truth/{frame_id}.json",
    ]


def visible_labels(scene: SynthScene, ideal: Render) -> dict[int, Ripeness]:
    """The label of each berry the render shows at least one pixel of, by id."""
    return {b.id: b.label for b in scene.berries if (ideal.instance_ids == b.id).any()}


def _mount(scene: SynthScene) -> np.ndarray:
    assert scene.camera_to_base is not None  # render_views refuses views of a scene without one
    return scene.camera_to_base


def _berry_points(
    scene: SynthScene, ideal: Render, frame: Frame, config: DatasetConfig, sensor: SensorConfig
) -> dict[int, np.ndarray]:
    """Each berry's points in one view: its true mask through the one perception path, less the
    points further than ``config.surface_sigmas`` noise sigmas from its pixel's true depth."""
    labels = visible_labels(scene, ideal)
    detections = [Instance(k, label, 1.0, ideal.instance_ids == k) for k, label in labels.items()]
    points = {i.id: kept_cloud(i).points for i in perceive(frame, detections).instances}
    if config.surface_sigmas > 0:
        points = {
            k: p[on_surface(p, ideal.depth_m, scene.camera, sensor, config.surface_sigmas)] for k, p in points.items()
        }
    return points


def _view_records(views: list[tuple[SynthScene, Frame]]) -> list[dict]:
    """The truth file's ``views``: each view's frame id and ``camera_to_base``, view 0 first."""
    return [{"frame": f.id, "camera_to_base": v.camera_to_base.tolist()} for v, f in views
            if v.camera_to_base is not None]  # fmt: skip


def _write_view(root: Path, scene: SynthScene, ideal: Render, frame: Frame) -> list[str]:
    """Write one view's frame and its instance masks (the berries it shows)."""
    labels = visible_labels(scene, ideal)
    write_frame(root / "frames", frame)
    write_id_masks(root / "frames" / "masks", frame.id, ideal.instance_ids, labels)
    return [f"frames/{kind}/{frame.id}.{ext}" for kind, ext in (("rgb", "png"), ("depth", "png"),
                                                                  ("masks", "png"), ("masks", "json"))]  # fmt: skip


def mount_record(scene: SynthScene) -> dict:
    """The truth file's record of where the arm stands: ``camera_to_base`` (4x4) and ``supports``
    (each ``name``, ``normal`` and ``offset`` in the base frame; see :class:`~stbtools.synth.scene.Support`)."""
    if scene.camera_to_base is None:
        return {}
    return {
        "camera_to_base": scene.camera_to_base.tolist(),
        "supports": [{"name": p.name, "normal": list(p.normal), "offset": p.offset} for p in scene.supports],
    }


SUMMARY_FILES = (COCO_FILE, DATASET_FILE, "frames/camera.json", f"frames/{FRAMES_INDEX}")  # written beside the scenes


@dataclass(frozen=True)
class SynthConfig:
    """The `synth scenes` stage: how many scenes, their seed, and how each is made and written."""

    count: Annotated[int, Range(1, 1_000_000)] = 10
    """Scenes to generate."""
    seed: int = 0
    """Dataset seed; the same seed gives the same bytes, and scene k the same scene in any run."""
    scene: SceneConfig = SceneConfig()
    """Layout of berries, leaves and stems, and the camera."""
    shapes: ShapeRanges = ShapeRanges()
    """Ranges of the procedural berries' shapes."""
    sensor: SensorConfig = SensorConfig()
    """The simulated D435i."""
    dataset: DatasetConfig = DatasetConfig()
    """What is written per berry, and the split of the scenes."""
    views: Annotated[int, Range(1, 16)] = 1
    """Registered views of each scene: view 0 as the scene's camera, the others turned about the
    truss (+30, -30, +60 ... degrees) within the reach of a wrist camera on the Z1."""

    def __post_init__(self) -> None:
        check_config(self)
        if self.dataset.pair_views > self.views:
            raise ConfigError(f"pair_views ({self.dataset.pair_views}) must be at most views ({self.views})")


def split_scenes(count: int, seed: int, config: DatasetConfig) -> list[str]:
    """The split of each of ``count`` scenes, placed by a seeded shuffle: as near the fractions as
    whole scenes allow (largest remainder), and every split whose fraction is above 0 gets at least
    one scene when there are scenes enough for each, so that no split asked for is empty."""
    fractions = {"train": config.train_fraction, "val": config.val_fraction,
                 "test": max(0.0, 1.0 - config.train_fraction - config.val_fraction)}  # fmt: skip
    ideal = {name: count * share for name, share in fractions.items()}
    counts = {name: int(value) for name, value in ideal.items()}
    by_remainder = sorted(SPLITS, key=lambda n: (-(ideal[n] - counts[n]), SPLITS.index(n)))
    for name in by_remainder[: count - sum(counts.values())]:
        counts[name] += 1
    wanted = [name for name in SPLITS if fractions[name] > 0]
    if count >= len(wanted):
        for name in wanted:
            if counts[name] == 0:
                counts[max(SPLITS, key=lambda n: counts[n])] -= 1
                counts[name] = 1
    order = np.random.default_rng([seed, 2]).permutation(count)
    split = np.empty(count, dtype=object)
    start = 0
    for name in SPLITS:
        split[order[start : start + counts[name]]] = name
        start += counts[name]
    return list(split)


def synthesize_folder(
    out: str | Path,
    config: SynthConfig = SynthConfig(),
    *,
    overwrite: bool = False,
    on_outcome: Callable[[Outcome], None] | None = None,
) -> StageRun[SynthDataset]:
    """Generate ``config.count`` seeded scenes into ``out`` (see the module docstring for the layout).

    Every configuration problem (impossible ranges, a camera that could be inside a berry, a bad
    template) raises before anything is written. Resumes like every batch.
    """
    require("pxr", "usd")  # the USD stages: fail before any work, not at every scene
    scene_config, sensor, dataset = config.scene, config.sensor, config.dataset
    template_file = template_path(scene_config.template) if scene_config.template else None
    template = read_template(template_file) if template_file else None
    camera = check_scene_config(scene_config, config.shapes, template)
    inputs = (template_file,) if template_file else ()
    output = OutputFolder(out, "synth-scenes", to_dict(config), overwrite, inputs=inputs, summaries=SUMMARY_FILES)
    root = output.root
    samples = [Sample(f"{k:06d}", inputs) for k in range(config.count)]
    split_of = dict(zip((s.id for s in samples), split_scenes(config.count, config.seed, dataset)))

    def process(sample: Sample) -> list[str]:
        k_seed = scene_seed(config.seed, int(sample.id))
        scene, ideal, frame = make_scene(sample.id, k_seed, scene_config, config.shapes, sensor, template)
        views = render_views(sample.id, scene, config.views, k_seed, sensor)
        return write_synth_scene(
            root, sample.id, k_seed, split_of[sample.id], scene, ideal, frame, dataset, sensor, views
        )

    outcomes = run_batch(samples, process, output, on_outcome)
    write_camera(root / "frames" / CAMERA_FILE, camera)  # after the batch: entering it needs OUT as it was
    return StageRun(
        outcomes, write_summary(root, [o.sample for o in outcomes if o.status != "failed"], to_dict(config))
    )


def write_summary(root: Path, frames: list[str], settings: dict) -> SynthDataset:
    """Merge the per-scene COCO files into ``coco.json`` and write ``dataset.json``: seed,
    config, counts and the pairs of each split."""
    images: list[CocoImage] = []
    annotations: list[CocoAnnotation] = []
    pairs: dict[str, list[str]] = {s: [] for s in SPLITS}
    counts = {"scenes": len(frames), "berries": 0, "visible_berries": 0, "ripe": 0, "unripe": 0, "pairs": 0}
    for frame_id in frames:
        coco = read_coco(root / COCO_FOLDER / f"{frame_id}.json")
        images += coco.images
        for ann in coco.annotations:
            annotations.append(replace(ann, id=len(annotations) + 1))
        truth = read_scene_truth(root / "truth" / f"{frame_id}.json")
        for berry in truth["berries"]:
            counts["berries"] += 1
            counts[berry["label"]] += 1
            counts["visible_berries"] += berry["visible_pixels"] > 0
            if berry["pair"]:
                pairs[truth["split"]].append(berry["pair"])
    counts["pairs"] = sum(len(p) for p in pairs.values())
    counts |= {f"pairs_{s}": len(p) for s, p in pairs.items()}
    write_coco(root / COCO_FILE, CocoDocument(images, annotations, COCO_CATEGORIES))
    write_frames_index(root / "frames" / FRAMES_INDEX, _frames_index(root, frames))
    dataset = SynthDataset(counts, pairs, settings)
    write_synth_dataset(root / DATASET_FILE, dataset)
    return dataset


def _frames_index(root: Path, frames: list[str]) -> FramesIndex:
    """The frames folder's index: every view's frame with its ``camera_to_base`` and its scene."""
    records = []
    for frame_id in frames:
        truth = read_scene_truth(root / "truth" / f"{frame_id}.json")
        views = truth.get("views") or [{"frame": frame_id, "camera_to_base": truth.get("camera_to_base")}]
        for view in views:
            pose = view["camera_to_base"]
            records.append(FrameRecord(view["frame"], camera_to_base=None if pose is None else pose_rows(pose),
                                       scene=frame_id))  # fmt: skip
    camera = read_camera(root / "frames" / CAMERA_FILE)
    # No path in it: the same seed gives the same bytes wherever the dataset is written.
    return FramesIndex("synth", "synth scenes", "simulated D435i views of synthetic scenes", camera, tuple(records))
