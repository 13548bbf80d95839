"""The segment stage: instance masks select each berry's points from the denoised scene, then a
per-instance outlier filter removes what the mask caught of the background and of flying pixels.

Filters (``SegmentConfig.outlier``):

- ``mad`` (published): keep points whose distance to the centroid is at most median + k * MAD;
- ``statistical``: Open3D-style mean distance to the k nearest neighbours, within mean + r * std;
- ``radius``: keep points with enough neighbours within a radius;
- ``none``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated, Literal

import cv2
import numpy as np

from stbtools.batch import Outcome, OutputFolder, Sample, run_batch
from stbtools.colour_segment import ColourSegmentConfig, draw_instances, segment_by_colour
from stbtools.config import FRACTION, POSITIVE, Range, check_config, to_dict
from stbtools.denoise import DenoiseConfig, DenoisedFrame, denoise_frame
from stbtools.errors import InputError
from stbtools.io.clouds import CLOUD_SUFFIXES, read_cloud, write_ply
from stbtools.io.frames import CAMERA_FILE, frame_files, frame_samples, read_camera, read_frame
from stbtools.io.images import write_png
from stbtools.io.masks import MaskSource, open_masks, parse_class_map
from stbtools.io.paths import input_files
from stbtools.io.scene import write_instances
from stbtools.types import Cloud, Instance, Ripeness

OutlierMethod = Literal["mad", "statistical", "radius", "none"]
# Bounds of cloud clustering (split_clusters): points, and neighbour pairs (16 bytes each).
MAX_CLUSTER_POINTS = 5_000_000
MAX_CLUSTER_LINKS = 100_000_000


@dataclass(frozen=True)
class SegmentConfig:
    """The segment stage (which includes denoising); the defaults are the published method's values."""

    masks: str = "auto"
    """Instance masks: a detector's COCO .json, or a folder of YOLO-seg labels, instance-id PNGs or
    one PNG per mask; "colour" for the built-in colour segmenter; "auto": FRAMES/masks if there is
    one, else the colour segmenter (the summary says which was used)."""
    class_map: str = ""
    """Detector class names to ripeness, e.g. "red=ripe,0=unripe" (added to the usual names)."""
    overlay: bool = False
    """Also write <frame>/overlay.png: the masks drawn over the frame."""
    label: Ripeness = "ripe"
    """Scene clouds only (no image, so no colour to tell ripeness by): the label of every berry."""
    outlier: OutlierMethod = "mad"
    """Per-instance outlier filter: mad (published), statistical, radius or none."""
    mad_factor: float = 3.0
    """mad: keep distances to the centroid up to median + mad_factor * MAD."""
    statistical_neighbours: Annotated[int, Range(1, 1000)] = 20
    """statistical: neighbours k whose mean distance is compared."""
    statistical_std_ratio: float = 2.0
    """statistical: keep mean distances up to mean + ratio * std."""
    radius_m: Annotated[float, POSITIVE] = 0.004
    """radius: neighbourhood radius, metres."""
    radius_min_neighbours: Annotated[int, Range(0, 100_000)] = 8
    """radius: neighbours a point needs within radius_m to be kept."""
    mask_erosion_px: Annotated[int, Range(0, 50)] = 1
    """Pixels eroded off each mask's border before extraction: a mask's rim is where flying
    pixels (depth mixed with the background) live; 0 keeps masks as given."""
    depth_edge_m: float = 0.01
    """Mask pixels whose 3x3 neighbourhood in the denoised depth spans more than this, metres, are
    dropped: stereo matching leaves flying pixels on both sides of every depth edge, also where a
    mask meets a nearer leaf or berry inside its outline; 0 turns it off."""
    min_score: Annotated[float, FRACTION] = 0.5
    """Detections scoring below this are dropped (the published YOLO confidence)."""
    min_points: Annotated[int, Range(1, None)] = 30
    """Instances left with fewer points are dropped, with the reason recorded."""
    cluster_link_m: Annotated[float, Range(0, 0.05, open_low=True)] = 0.003
    """Clouds without masks: points closer than this, metres, belong to one berry (about 3 pixel
    spacings of a D435i at 0.6 m, and less than the gap between neighbouring berries)."""

    denoise: DenoiseConfig = DenoiseConfig()
    """The denoise stage's parameters, applied to each frame first."""
    colour: ColourSegmentConfig = ColourSegmentConfig()
    """The colour segmenter's thresholds (used when masks are "colour", or "auto" finds none)."""

    def __post_init__(self) -> None:
        check_config(self)
        parse_class_map(self.class_map)  # a malformed map fails here, before any work


@dataclass(frozen=True)
class Dropped:
    """An instance the stage dropped, and why."""

    id: int
    label: str
    reason: str


@dataclass(frozen=True, eq=False)
class Segmentation:
    """Result of the segment stage for one frame: kept instances (with clouds) and dropped ones."""

    instances: list[Instance]
    dropped: list[Dropped]


def remove_outliers(points: np.ndarray, config: SegmentConfig = SegmentConfig()) -> np.ndarray:
    """(n,) bool keep-mask of (n, 3) points under ``config.outlier``."""
    n = len(points)
    if config.outlier == "none" or n < 3:
        return np.ones(n, bool)
    if config.outlier == "mad":
        dist = np.linalg.norm(points - points.mean(axis=0), axis=1)
        median = np.median(dist)
        return dist <= median + config.mad_factor * np.median(np.abs(dist - median))
    # Imported here: the default filter (mad) needs no tree, and scipy.spatial loads slowly.
    from scipy.spatial import cKDTree

    tree = cKDTree(points)
    if config.outlier == "statistical":
        k = min(config.statistical_neighbours, n - 1)
        mean_dist = tree.query(points, k + 1)[0][:, 1:].mean(axis=1)
        return mean_dist <= mean_dist.mean() + config.statistical_std_ratio * mean_dist.std()
    counts = tree.query_ball_point(points, config.radius_m, return_length=True) - 1
    return counts >= config.radius_min_neighbours


def split_clusters(points: np.ndarray, config: SegmentConfig = SegmentConfig()) -> list[np.ndarray]:
    """Split a masked scene cloud with no per-instance masks into berries.

    Points within ``config.cluster_link_m`` of each other are linked; each connected group of at
    least ``config.min_points`` points, after the outlier filter, is one berry. Returns the index
    arrays into (n, 3) ``points``, largest cluster first.
    """
    from scipy.sparse import coo_matrix  # here: only clouds without masks need them
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    if len(points) > MAX_CLUSTER_POINTS:
        raise InputError(f"a scene cloud of {len(points)} points is more than the {MAX_CLUSTER_POINTS} split into "
                         "berries here (a D435i frame has at most 1,000,000): thin it first")  # fmt: skip
    tree = cKDTree(points)
    links = int(tree.query_ball_point(points, config.cluster_link_m, return_length=True).sum())
    if links > MAX_CLUSTER_LINKS:  # the pairs below would take more memory than the machine may have
        raise InputError(f"the scene cloud is too dense to split: {links} neighbour pairs within cluster_link_m "
                         f"{config.cluster_link_m} m (at most {MAX_CLUSTER_LINKS}); lower cluster_link_m or thin it")  # fmt: skip
    pairs = tree.query_pairs(config.cluster_link_m, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs), bool), (pairs[:, 0], pairs[:, 1])), shape=(len(points),) * 2)
    _, labels = connected_components(graph, directed=False)
    clusters = []
    for label in np.argsort(-np.bincount(labels), kind="stable"):
        index = np.flatnonzero(labels == label)
        if len(index) < config.min_points:
            break
        index = index[remove_outliers(points[index], config)]
        if len(index) >= config.min_points:
            clusters.append(index)
    return clusters


def extract_instances(
    scene: DenoisedFrame, detections: list[Instance], config: SegmentConfig = SegmentConfig()
) -> Segmentation:
    """Give each detection the scene points under its mask, filtered for outliers.

    Parameters
    ----------
    scene : the denoised frame.
    detections : instances whose ``mask`` is (h, w) bool, the frame's image size.
    """
    h, w = scene.depth_m.shape
    kept, dropped = [], []
    for det in detections:
        if det.mask is None:
            raise InputError(f"instance {det.id} has no mask")
        if det.mask.shape != (h, w):
            raise InputError(
                f"mask of instance {det.id} is {det.mask.shape[1]}x{det.mask.shape[0]}, the frame is {w}x{h}"
            )
        if det.score < config.min_score:
            dropped.append(Dropped(det.id, det.label, f"score {det.score:.2f} below {config.min_score}"))
            continue
        cloud = scene.cloud(_instance_pixels(scene.depth_m, det.mask, config))
        if len(cloud):
            cloud = cloud.select(remove_outliers(cloud.points, config))
        if len(cloud) < config.min_points:
            dropped.append(
                Dropped(det.id, det.label, f"{len(cloud)} points after filtering, fewer than {config.min_points}")
            )
            continue
        kept.append(replace(det, cloud=cloud))
    return Segmentation(kept, dropped)


def kept_cloud(inst: Instance) -> Cloud:
    """The cloud of an instance kept by :func:`extract_instances`; InputError for a detection
    whose points were never extracted."""
    if inst.cloud is None:
        raise InputError(f"instance {inst.id} has no cloud: its points were never extracted")
    return inst.cloud


def _instance_pixels(depth_m: np.ndarray, mask: np.ndarray, config: SegmentConfig) -> np.ndarray:
    """Row-major indices of the mask's pixels that have depth and survive the rim filters
    (erosion, depth edges). Works on the mask's bounding box, not the whole image."""
    x, y, w, h = cv2.boundingRect(mask.view(np.uint8))
    if w == 0:
        return np.empty(0, np.int64)
    pad = config.mask_erosion_px + 1  # so that every mask pixel sees its whole neighbourhood
    y0, x0 = max(y - pad, 0), max(x - pad, 0)
    rows, cols = slice(y0, y + h + pad), slice(x0, x + w + pad)
    crop, depth = mask[rows, cols], depth_m[rows, cols]
    if config.mask_erosion_px:
        size = 2 * config.mask_erosion_px + 1
        crop = cv2.erode(crop.view(np.uint8), np.ones((size, size), np.uint8)).view(bool)
    keep = crop & (depth > 0)
    if config.depth_edge_m > 0:
        # Pixels without depth are not neighbours: they would make every hole's rim an edge.
        kernel = np.ones((3, 3), np.uint8)
        span = cv2.dilate(depth, kernel) - cv2.erode(np.where(depth > 0, depth, np.float32(np.inf)), kernel)
        keep &= span <= config.depth_edge_m
    r, c = np.nonzero(keep)
    return (r + y0) * depth_m.shape[1] + (c + x0)


def segment_folder(
    src: str | Path,
    out: str | Path,
    config: SegmentConfig = SegmentConfig(),
    *,
    overwrite: bool = False,
    on_outcome: Callable[[Outcome], None] | None = None,
) -> list[Outcome]:
    """Segment every frame of a frames folder, or every masked scene cloud of a folder of clouds
    (:func:`split_clusters`: clouds carry no masks), into ``out/<frame>/``: one PLY per berry and
    ``instances.json`` (written last, so its presence means the frame is complete). Frames use
    ``config.masks`` (see :class:`SegmentConfig`); a frame without berries gets an
    ``instances.json`` listing none. Resumes like every batch."""
    src = Path(src)
    if src.is_file() or (src.is_dir() and not (src / CAMERA_FILE).exists() and not (src / "rgb").is_dir()):
        return _segment_clouds(src, Path(out), config, overwrite, on_outcome)
    camera = read_camera(src / CAMERA_FILE)
    masks = config.masks
    if masks == "auto":
        masks = str(src / "masks") if (src / "masks").exists() else "colour"
    source = None if masks == "colour" else open_masks(masks, parse_class_map(config.class_map))
    samples = frame_samples(src)
    if source is not None:
        _check_mask_names(source, [frame_files(src, s.id)[0] for s in samples])
        samples = [replace(s, inputs=s.inputs + _mask_files(Path(masks), s.id)) for s in samples]
    used = "colour" if source is None else f"{source.kind}:{Path(masks).resolve()}"
    settings = to_dict(replace(config, masks=used))
    output = OutputFolder(out, "segment", settings, overwrite, inputs=(src,) if source is None else (src, Path(masks)))

    def process(sample: Sample) -> list[str]:
        frame = read_frame(src, sample.id, camera)
        if source is None:
            detections = segment_by_colour(frame.rgb, config.colour)
        else:
            detections = source.read(sample.id, frame_files(src, sample.id)[0].name, frame.depth.shape)
        result = extract_instances(denoise_frame(frame, config.denoise), detections, config)
        written = []
        if config.overlay:
            write_png(output.root / sample.id / "overlay.png", draw_instances(frame.rgb, detections))
            written.append(f"{sample.id}/overlay.png")
        return written + write_segmentation(output.root, sample.id, result)

    return run_batch(samples, process, output, on_outcome)


def write_segmentation(root: Path, frame_id: str, result: Segmentation) -> list[str]:
    """Write ``root/<frame_id>/``: one PLY per instance, then ``instances.json`` (last, so that its
    presence means the frame is complete). Returns the paths written, relative to ``root``."""
    folder = root / frame_id
    records, written = [], []
    for inst in result.instances:
        cloud = kept_cloud(inst)
        name = f"{inst.id:03d}_{inst.label}.ply"
        write_ply(folder / name, cloud)
        written.append(f"{frame_id}/{name}")
        records.append(
            {
                "id": inst.id,
                "label": inst.label,
                "score": round(float(inst.score), 6),
                "class_name": inst.class_name,
                "points": len(cloud),
                "centroid_m": [round(float(c), 6) for c in cloud.points.mean(axis=0)],
                "cloud": name,
            }
        )
    dropped = [{"id": d.id, "label": d.label, "reason": d.reason} for d in result.dropped]
    return [*written, f"{frame_id}/{write_instances(folder, frame_id, records, dropped)}"]


def _segment_clouds(
    src: Path, out: Path, config: SegmentConfig, overwrite: bool, on_outcome: Callable[[Outcome], None] | None
) -> list[Outcome]:
    """Masked scene clouds (one file per frame, all berries of the frame) into berries. Points
    outside the denoise range (e.g. the zero-depth points at the origin that a mask extraction
    leaves) are dropped first; every berry gets ``config.label``."""
    files = input_files(src, CLOUD_SUFFIXES, "point clouds or frames (camera.json, rgb/, depth/)")
    settings = to_dict(replace(config, masks="clouds"))
    output = OutputFolder(out, "segment", settings, overwrite, inputs=(src,))

    def process(sample: Sample) -> list[str]:
        cloud = read_cloud(sample.inputs[0])
        z = cloud.points[:, 2]
        cloud = cloud.select((z >= config.denoise.min_range_m) & (z <= config.denoise.max_range_m))
        clusters = split_clusters(cloud.points, config)
        instances = [
            Instance(k, config.label, 1.0, None, cloud=cloud.select(index)) for k, index in enumerate(clusters, start=1)
        ]
        return write_segmentation(output.root, sample.id, Segmentation(instances, []))

    return run_batch([Sample(p.stem, (p,)) for p in files], process, output, on_outcome)


def _check_mask_names(source: MaskSource, rgb_files: list[Path]) -> None:
    """A COCO file naming images the frames folder does not have was made for other frames."""
    names = source.frame_names()
    if names is None:
        return
    missing = sorted(names - {rgb.name for rgb in rgb_files})
    if missing:
        shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
        raise InputError(f"annotates images that are not in the frames folder: {shown}", source.path)


def _mask_files(masks: Path, frame_id: str) -> tuple[Path, ...]:
    """The mask files of one frame, hashed with its inputs so that changed masks are redone."""
    if masks.is_file():
        return (masks,)
    own = sorted(masks.glob(f"{frame_id}.*")) + sorted((masks / frame_id).glob("*.png"))
    return tuple(p for p in own if p.is_file())
