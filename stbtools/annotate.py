"""Folder-level annotation: align the template to every partial cloud (`annotate align`), and
review existing labels (`annotate check`).

Both run through :func:`stbtools.batch.run_batch` (manifest, resume, per-sample error record).
``align`` writes ``OUT/<stem>.json`` (pose, scores, method, config) and ``OUT/<stem>.npz`` in the
published completion-pair format; ``check`` writes ``OUT/qa/<stem>.json`` per sample, then
``OUT/qa.json`` (every sample) and ``OUT/qa.html`` (a review sheet, renders in ``OUT/renders/``).
"""

from __future__ import annotations

import csv
import html
import io
import json
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from stbtools.align import (
    AlignConfig,
    Alignment,
    Template,
    align_template,
    load_template,
    make_template,
)
from stbtools.batch import Outcome, OutputFolder, Sample, run_batch
from stbtools.config import to_dict
from stbtools.errors import ConfigError, InputError
from stbtools.geometry import check_berry_cloud, pose_from_pairs, transform_points
from stbtools.io.atomic import write_bytes, write_json
from stbtools.io.clouds import (
    CLOUD_SUFFIXES,
    CompletionPair,
    read_cloud,
    read_pair,
    write_pair,
)
from stbtools.metrics import nearest_distances
from stbtools.segment import remove_outliers
from stbtools.synth.ellipsoids import D435I_COLOUR_640
from stbtools.synth.sensor import SensorConfig, simulate_depth
from stbtools.types import Camera

INIT_SUFFIXES = (".json", ".csv")


def list_clouds(input_path: str | Path) -> list[Path]:
    """The point-cloud files of a folder (sorted), or the one file given."""
    path = Path(input_path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise InputError("no such file or folder", path)
    files = sorted(p for p in path.iterdir() if p.suffix.lower() in CLOUD_SUFFIXES and p.is_file())
    if not files:
        raise InputError(f"holds no point clouds ({', '.join(CLOUD_SUFFIXES)})", path)
    return files


def read_partial(path: Path) -> np.ndarray:
    """(n, 3) partial cloud of a file: ``src_pcd`` of a published ``.npz``, else the cloud's points."""
    return read_pair(path).partial if path.suffix.lower() == ".npz" else read_cloud(path).points


# --- starting poses ------------------------------------------------------------------------------


def read_init(path: str | Path, with_scale: bool = False) -> np.ndarray:
    """A starting pose from a file: JSON with ``"transform"`` (4x4) or a bare 4x4 list; or picked
    pairs, as JSON ``{"pairs": [{"template": [x, y, z], "partial": [x, y, z]}, ...]}`` or CSV rows
    ``template_x,template_y,template_z,partial_x,partial_y,partial_z`` (a header row is optional).
    Metres."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror or exc}", path) from None
    if path.suffix.lower() == ".csv":
        rows = [r for r in csv.reader(text.splitlines()) if r and not r[0].lstrip().startswith("#")]
        if rows and not _is_number(rows[0][0]):
            rows = rows[1:]
        try:
            table = np.array([[float(v) for v in r] for r in rows], dtype=np.float64).reshape(-1, 6)
        except ValueError:
            raise InputError("pick CSV rows must hold 6 numbers: template x y z, partial x y z", path) from None
        return pose_from_pairs(table[:, :3], table[:, 3:], with_scale, path)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"malformed JSON: {exc}", path) from None
    if isinstance(data, dict) and "pairs" in data:
        try:
            a = np.array([p["template"] for p in data["pairs"]], dtype=np.float64).reshape(-1, 3)
            b = np.array([p["partial"] for p in data["pairs"]], dtype=np.float64).reshape(-1, 3)
        except (KeyError, TypeError, ValueError):
            raise InputError("each pair needs 'template' and 'partial' as [x, y, z] in metres", path) from None
        return pose_from_pairs(a, b, with_scale, path)
    matrix = data.get("transform") if isinstance(data, dict) else data
    try:
        pose = np.array(matrix, dtype=np.float64)
    except (TypeError, ValueError):
        pose = np.empty(0)
    if pose.shape != (4, 4) or not np.isfinite(pose).all():
        raise InputError("expected a 4x4 'transform' or a list of 'pairs'", path)
    return pose


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _json_ready(config) -> dict:
    """A config as it reads back from the manifest (tuples become lists), so a rerun compares equal."""
    return json.loads(json.dumps(to_dict(config)))


def _init_for(init: Path | None, cloud: Path) -> Path | None:
    """The starting-pose file of one sample: ``init`` itself, or ``init/<stem>.json|.csv``."""
    if init is None or init.is_file():
        return init
    for suffix in INIT_SUFFIXES:
        if (init / f"{cloud.stem}{suffix}").is_file():
            return init / f"{cloud.stem}{suffix}"
    return None


# --- annotate align ------------------------------------------------------------------------------


PRIORS = ("none", "learned")


def fit_to_complete(template: Template, complete: np.ndarray, iterations: int = 30) -> np.ndarray:
    """(4, 4) rigid template-to-camera pose fitting ``template`` to a whole berry's cloud
    (``complete``, (m, 3) metres): point-to-point ICP from the cloud's principal long axis in both
    senses, 8 turns about it each, the start of least RMS error kept. A whole berry leaves no
    ambiguity but these, unlike a partial cap."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(template.points))
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(complete))
    centre = complete.mean(axis=0)
    axis = np.linalg.eigh((complete - centre).T @ (complete - centre))[1][:, 2]
    best = None
    for sense in (1.0, -1.0):
        to_axis = Rotation.align_vectors([sense * axis], [[0.0, 1.0, 0.0]])[0]
        for k in range(8):
            start = np.eye(4)
            start[:3, :3] = (Rotation.from_rotvec(axis * np.pi * k / 4) * to_axis).as_matrix()
            start[:3, 3] = centre - start[:3, :3] @ template.points.mean(axis=0)
            fit = reg.registration_icp(source, target, 0.01, start, reg.TransformationEstimationPointToPoint(),
                                       reg.ICPConvergenceCriteria(max_iteration=iterations))  # fmt: skip
            if best is None or fit.inlier_rmse < best.inlier_rmse:
                best = fit
    return np.asarray(best.transformation)


def align_with_prior(partial: np.ndarray, template: Template, completer, config: AlignConfig = AlignConfig(),
                     seed: int = 0, source: str | Path | None = None) -> Alignment:  # fmt: skip
    """The pose the published labellers would likely give: ``completer`` (the learned completion,
    trained on their labels) completes the partial and the template is fitted to that whole berry;
    the pose is scored against the partial like any alignment, not refined on it (refinement
    moves it to the geometric fit, away from the labelling habits: docs/annotate.md)."""
    partial = check_berry_cloud(partial, source)
    completed = completer.complete([partial])[0]
    # At most 1024 of the completion's points: a denser completion poses the template no better
    # (16,384-point shape, published test labels: 1.67 mm on 1024 of them, 1.78 on all) and slower.
    pose = fit_to_complete(template, completed[:: max(1, len(completed) // 1024)])
    scored = align_template(partial, template, replace(config, refine_iterations=0, scale_mode="fixed"), seed,
                            init=pose, source=source)  # fmt: skip
    return replace(scored, method=f"learned prior ({completer.name} completion, template fitted to it)")


def align_folder(
    input_path: str | Path,
    out: str | Path,
    template_path: str | Path,
    config: AlignConfig = AlignConfig(),
    seed: int = 0,
    init: str | Path | None = None,
    overwrite: bool = False,
    on_outcome: Callable[[Outcome], None] = lambda outcome: None,
    prior: str = "none",
) -> list[Outcome]:
    """Align the template to every partial cloud of ``input_path`` (a folder or one file).

    Writes ``OUT/<stem>.json`` (``transform``, ``scale``, scores, ``view``, ``method``, ``config``,
    ``seed``) and ``OUT/<stem>.npz`` (``src_pcd`` the partial, ``model_pcd_transformed`` the posed
    template, ``transform_gt`` the pose). ``init`` is a pose or pick file for every sample, or a
    folder of ``<stem>.json``/``<stem>.csv`` (samples without one are searched globally).
    ``prior`` 'learned' poses samples without a starting pose by :func:`align_with_prior`.
    """
    if prior not in PRIORS:
        raise ConfigError(f"--prior must be one of {', '.join(PRIORS)}, got {prior!r}")
    completer = None
    if prior == "learned":
        from stbtools.complete import make_completer

        completer = make_completer("learned")  # the weights load once, before any sample
    template_path = Path(template_path)
    template = load_template(template_path)
    init_path = None if init is None else Path(init)
    if init_path is not None and not init_path.exists():
        raise InputError("no such file or folder", init_path)
    clouds = list_clouds(input_path)
    samples = []
    for cloud in clouds:
        start = _init_for(init_path, cloud)
        samples.append(Sample(cloud.stem, (cloud, template_path) + ((start,) if start else ())))
    settings = {"align": _json_ready(config), "seed": seed, "prior": prior}
    sources = [Path(input_path), template_path, *([init_path] if init_path else [])]
    folder = OutputFolder(out, "annotate-align", settings, overwrite, inputs=sources)

    def process(sample: Sample) -> list[str]:
        cloud = sample.inputs[0]
        pose = read_init(sample.inputs[2], config.scale_mode != "fixed") if len(sample.inputs) > 2 else None
        if pose is None and completer is not None:
            alignment = align_with_prior(read_partial(cloud), template, completer, config, seed, source=cloud)
        else:
            alignment = align_template(read_partial(cloud), template, config, seed, pose, source=cloud)
        return write_alignment(folder.root, cloud, alignment, template, config, seed)

    return run_batch(samples, process, folder, on_outcome)


def write_alignment(root: Path, cloud: Path, alignment: Alignment, template: Template, config: AlignConfig,
                    seed: int) -> list[str]:  # fmt: skip
    """Write ``<stem>.npz`` then ``<stem>.json`` into ``root``; returns their names."""
    stem = cloud.stem
    write_pair(root / f"{stem}.npz", CompletionPair(read_partial(cloud), alignment.apply(template), alignment.transform))
    write_json(root / f"{stem}.json", {"sample": stem, "input": cloud.name, **alignment.as_dict(),
                                       "config": to_dict(config), "seed": seed})  # fmt: skip
    return [f"{stem}.npz", f"{stem}.json"]


# --- annotate check ------------------------------------------------------------------------------


@dataclass(frozen=True)
class CheckConfig:
    """Label review thresholds. Defaults from the published real ``train/`` labels, whose good
    labels have a partial-to-ground-truth mean distance of 1.2 to 2.8 mm and whose plainly wrong
    ones 4.6 mm and more."""

    max_partial_distance_m: float = 0.0035
    """Flag when the partial's mean distance to its ground truth exceeds this, metres."""
    near_m: float = 0.005
    """A partial point within this of the ground truth counts as on it, metres."""
    min_near_fraction: float = 0.8
    """Flag when fewer of the partial's points than this are on the ground truth, fraction."""
    max_free_space_violation: float = 0.35
    """Flag when more of the ground truth's camera-facing points than this lie in front of observed
    points (the label is too near the camera), fraction."""
    max_transform_error_m: float = 0.001
    """With a template given: flag when ``transform_gt`` applied to it misses the stored ground
    truth by more than this (mean point distance), metres."""


def check_pair(pair: CompletionPair, config: CheckConfig = CheckConfig(), template: Template | None = None,
               source: str | Path | None = None) -> dict:  # fmt: skip
    """Review one label: distances, free-space violation, transform consistency, flag and reasons.

    Returns a JSON-ready dict: ``flagged``, ``reasons`` (list of str), ``partial_to_gt_mean_m``,
    ``partial_to_gt_p90_m``, ``near_fraction``, ``free_space_violation``, ``view``, and, with a
    template and a ``transform_gt``, ``transform_error_m``.
    """
    if pair.complete is None:
        raise InputError("no ground truth ('model_pcd_transformed') to check", source)
    partial = check_berry_cloud(pair.partial, source)
    gt = make_template(pair.complete, source=source)  # outward normals of the complete cloud
    d_partial, _ = nearest_distances(partial, gt.points)
    record = {
        "partial_to_gt_mean_m": float(d_partial.mean()),
        "partial_to_gt_p90_m": float(np.percentile(d_partial, 90)),
        "near_fraction": float(np.mean(d_partial <= config.near_m)),
    }
    # Score the ground truth as a pose of itself: the same free-space test the aligner uses, on the
    # observed points as they are.
    raw = AlignConfig(refine_iterations=0, depth_bias_m=0.0)
    identity = align_template(partial, gt, raw, init=np.eye(4), source=source)
    record["free_space_violation"] = identity.free_space_violation
    record["view"] = identity.view
    reasons = []
    if record["partial_to_gt_mean_m"] > config.max_partial_distance_m:
        reasons.append(f"partial is {1e3 * record['partial_to_gt_mean_m']:.1f} mm from the ground truth on average "
                       f"(limit {1e3 * config.max_partial_distance_m:g} mm)")  # fmt: skip
    if record["near_fraction"] < config.min_near_fraction:
        reasons.append(f"only {100 * record['near_fraction']:.0f} % of the partial lies within "
                       f"{1e3 * config.near_m:g} mm of the ground truth")  # fmt: skip
    if record["free_space_violation"] > config.max_free_space_violation:
        reasons.append(f"{100 * record['free_space_violation']:.0f} % of the ground truth's camera-facing side "
                       "lies in front of observed points")  # fmt: skip
    if template is not None and pair.transform is not None:
        moved = transform_points(pair.transform, template.points)
        if len(moved) == len(gt.points):
            error = float(np.linalg.norm(moved - gt.points, axis=1).mean())
        else:
            error = float(np.mean(nearest_distances(moved, gt.points)))
        record["transform_error_m"] = error
        if error > config.max_transform_error_m:
            reasons.append(f"transform_gt puts the template {1e3 * error:.1f} mm from the stored ground truth (stale)")
    record["flagged"] = bool(reasons)
    record["reasons"] = reasons
    return record


def render_pair(path: Path, partial: np.ndarray, complete: np.ndarray, title: str) -> None:
    """A PNG of the partial (blue) and ground truth (red) from the camera, the side and above."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    figure = Figure(figsize=(9, 3.2), dpi=90)
    centre = complete.mean(0)
    views = (("camera (x right, y down)", 0, 1), ("side (z right, y down)", 2, 1), ("above (x right, z down)", 0, 2))
    for k, (name, u, v) in enumerate(views):
        ax = figure.add_subplot(1, 3, k + 1)
        ax.scatter(1e3 * (complete[:, u] - centre[u]), 1e3 * (complete[:, v] - centre[v]), s=2, c="#d62728", alpha=0.35)
        ax.scatter(1e3 * (partial[:, u] - centre[u]), 1e3 * (partial[:, v] - centre[v]), s=2, c="#1f77b4")
        ax.set_aspect("equal")
        ax.invert_yaxis()
        ax.set_title(name, fontsize=8)
        ax.tick_params(labelsize=7)
        ax.set_xlabel("mm", fontsize=7)
    figure.suptitle(title, fontsize=9)
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", metadata={"Software": None})  # no version stamp: same bytes
    write_bytes(path, buffer.getvalue())


def check_folder(
    input_path: str | Path,
    out: str | Path,
    config: CheckConfig = CheckConfig(),
    template_path: str | Path | None = None,
    overwrite: bool = False,
    on_outcome: Callable[[Outcome], None] = lambda outcome: None,
) -> tuple[list[Outcome], list[dict]]:
    """Review the labels of every ``.npz`` pair in ``input_path`` (published files or ``annotate
    align`` output). Returns the batch outcomes and the records written to ``OUT/qa.json``."""
    template = None if template_path is None else load_template(template_path)
    pairs = [p for p in list_clouds(input_path) if p.suffix.lower() == ".npz"]
    if not pairs:
        raise InputError("holds no .npz completion pairs to check", input_path)
    extra = () if template_path is None else (Path(template_path),)
    samples = [Sample(p.stem, (p, *extra)) for p in pairs]
    folder = OutputFolder(out, "annotate-check", {"check": _json_ready(config)}, overwrite,
                          inputs=(Path(input_path), *extra), summaries=("qa.json", "qa.html"))  # fmt: skip

    def process(sample: Sample) -> list[str]:
        path = sample.inputs[0]
        pair = read_pair(path)
        record = {"sample": sample.id, "input": path.name, **check_pair(pair, config, template, path)}
        written = []
        if record["flagged"]:
            render_pair(folder.root / "renders" / f"{sample.id}.png", pair.partial, pair.complete, sample.id)
            written.append(f"renders/{sample.id}.png")
        write_json(folder.root / "qa" / f"{sample.id}.json", record)
        return [*written, f"qa/{sample.id}.json"]

    outcomes = run_batch(samples, process, folder, on_outcome)
    records = []
    for outcome in outcomes:
        if outcome.status == "failed":
            records.append({"sample": outcome.sample, "flagged": True, "reasons": [f"could not be checked: {outcome.message}"]})
        else:
            records.append(json.loads((folder.root / "qa" / f"{outcome.sample}.json").read_text()))
    write_json(folder.root / "qa.json", records)
    write_bytes(folder.root / "qa.html", review_sheet(records, config).encode())
    return outcomes, records


def review_sheet(records: list[dict], config: CheckConfig) -> str:
    """A self-contained HTML page: flagged samples first, with their reasons and renders
    (``renders/<sample>.png`` next to it), then a table of every sample's numbers."""
    flagged = [r for r in records if r["flagged"]]
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>stbtools label review</title>",
        "<style>body{font-family:sans-serif;margin:2em}table{border-collapse:collapse}td,th{border:1px solid #ccc;"
        "padding:2px 6px;font-size:13px}.f{background:#fdd}img{max-width:100%}</style></head><body>",
        f"<h1>Label review</h1><p>{len(flagged)} of {len(records)} samples flagged. Partial in blue, ground truth "
        f"in red. Thresholds: mean partial-to-ground-truth distance {1e3 * config.max_partial_distance_m:g} mm, "
        f"{100 * config.min_near_fraction:g} % within {1e3 * config.near_m:g} mm, free-space violation "
        f"{100 * config.max_free_space_violation:g} %.</p>",
    ]
    for r in flagged:
        sample = html.escape(r["sample"])
        parts.append(f"<h2>{sample}</h2><ul>" + "".join(f"<li>{html.escape(x)}</li>" for x in r["reasons"]) + "</ul>")
        if "partial_to_gt_mean_m" in r:
            parts.append(f"<img src='renders/{sample}.png' alt='{sample}'>")
    parts.append("<h2>All samples</h2><table><tr><th>sample</th><th>flagged</th><th>mean partial-GT (mm)</th>"
                 "<th>within near (%)</th><th>free-space violation (%)</th></tr>")  # fmt: skip
    for r in records:
        cells = [f"{factor * r[key]:.2f}" if key in r else "-" for key, factor in
                 (("partial_to_gt_mean_m", 1e3), ("near_fraction", 100), ("free_space_violation", 100))]  # fmt: skip
        parts.append(f"<tr class='{'f' if r['flagged'] else ''}'><td>{html.escape(r['sample'])}</td>"
                     f"<td>{'yes' if r['flagged'] else ''}</td>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")  # fmt: skip
    parts.append("</table></body></html>\n")
    return "\n".join(parts)


# --- synthetic partials with known poses ---------------------------------------------------------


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
    ``visible_fraction`` of its whole surface is seen (about half is, unoccluded); :func:`stbtools.synth.sensor.simulate_depth` adds disparity noise,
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
    hull = ConvexHull(template.points)
    triangles = template.points[hull.simplices]
    area = np.linalg.norm(np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]), axis=1)
    pick = rng.choice(len(triangles), 60000, p=area / area.sum())
    u, v = rng.random((2, len(pick)))
    flip = u + v > 1
    u, v = np.where(flip, 1 - u, u), np.where(flip, 1 - v, v)
    tri = triangles[pick]
    surface = tri[:, 0] + u[:, None] * (tri[:, 1] - tri[:, 0]) + v[:, None] * (tri[:, 2] - tri[:, 0])
    cam = transform_points(pose, surface)
    col, row = np.rint(camera.project(cam)).astype(int).T
    inside = (col >= 0) & (col < camera.width) & (row >= 0) & (row < camera.height) & (cam[:, 2] > 0)
    wall = float(cam[:, 2].max() + 0.3)
    depth = np.full((camera.height, camera.width), wall)
    np.minimum.at(depth, (row[inside], col[inside]), cam[inside, 2])
    berry = depth < wall
    # Surface samples that win the z-buffer are the visible ones; an unoccluded view sees about
    # half of the surface, so a leaf edge across the image hides what is beyond a seeded line
    # until ``visible_fraction`` of the whole surface remains.
    seen = inside.copy()
    seen[inside] = cam[inside, 2] <= depth[row[inside], col[inside]] + 5e-4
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


def hanging_pose(rng: np.random.Generator, tilt_rad: float = 0.25) -> np.ndarray:
    """(4, 4) template-to-camera pose of a hanging berry: calyx end (template +y) up (camera -y),
    tilted by normal(0, ``tilt_rad``) Euler angles as :func:`stbtools.synth.ellipsoids.berry_scene`
    tilts its berries, 0.30 to 0.45 m in front of the camera."""
    rotation = Rotation.from_euler("xyz", rng.normal(0, tilt_rad, 3)) * Rotation.from_rotvec([np.pi, 0, 0])
    pose = np.eye(4)
    pose[:3, :3] = rotation.as_matrix()
    pose[:3, 3] = [rng.uniform(-0.05, 0.05), rng.uniform(-0.04, 0.04), rng.uniform(0.30, 0.45)]
    return pose
