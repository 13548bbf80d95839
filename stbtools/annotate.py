"""Folder-level annotation: align the template to every partial cloud (`annotate align`), and
review existing labels (`annotate check`).

Both run through :func:`stbtools.batch.run_batch` (manifest, resume, per-sample error record).
``align`` writes ``OUT/<stem>.json`` (pose, scores, method, config) and ``OUT/<stem>.npz`` in the
published completion-pair format; ``check`` writes ``OUT/qa/<stem>.json`` per sample, then
``OUT/qa.json`` (every sample), ``OUT/qa.html`` (a static review sheet, renders in
``OUT/renders/``) and ``OUT/review.html`` (the interactive review page: :mod:`stbtools.review`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from scipy.spatial.transform import Rotation

from stbtools.align import AlignConfig, Alignment, Template, align_template, load_template, make_template
from stbtools.batch import Outcome, OutputFolder, Sample, note, run_batch
from stbtools.config import FRACTION, Range, check_config, to_dict
from stbtools.data import template_path
from stbtools.errors import InputError
from stbtools.geometry import check_berry_cloud, pose_from_pairs, transform_points
from stbtools.io.atomic import write_bytes
from stbtools.io.clouds import CLOUD_SUFFIXES, CompletionPair, read_partial, read_partial_file, write_pair
from stbtools.io.documents import (
    QA_FILE,
    QA_FOLDER,
    AlignmentRecord,
    QARecord,
    read_alignment_record,
    read_qa_record,
    write_alignment_record,
    write_qa,
    write_qa_record,
)
from stbtools.io.manifest import folder_stage
from stbtools.io.paths import input_files
from stbtools.io.poses import pose_file, read_pose
from stbtools.metrics import nearest_distances
from stbtools.review import REVIEW_PAGE, pose_change, refit, write_review_page
from stbtools.stage import StageRun

QA_FILES = (QA_FILE, "qa.html", REVIEW_PAGE)
ALIGN_STAGE = "annotate-align"  # the stage named in align's manifest


# --- annotate align ------------------------------------------------------------------------------


@dataclass(frozen=True)
class AnnotateConfig:
    """The `annotate align` stage: the template, where each alignment starts, and the search."""

    template: str
    """Template to align: a shipped one by name (default, calyx, ...) or a mesh (.obj, .stl, .ply
    with faces) or point set (.xyz, .ply, .pcd, .npz), metres."""
    init: str = ""
    """Starting pose (4x4 JSON) or picked point pairs (JSON or CSV) for every partial, or a folder
    of <stem>.json/.csv; the pose is then refined instead of searched. Empty: searched."""
    prior: Literal["none", "learned"] = "none"
    """learned: pose partials without a starting pose as the published labellers did (the learned
    completion trained on their labels alone completes the partial and the template is fitted to
    it); needs the learn extra."""
    seed: int = 0
    """Seed of the hypothesis grid and subsamples."""
    align: AlignConfig = AlignConfig()
    """The aligner's search and scoring."""
    ambiguous_deg: Annotated[float, Range(0.0, 180.0)] = 20.0
    """A pose is ambiguous, to be reviewed, when near-best axes lie more than this apart, degrees
    (its ``ambiguity_rad``; the summary counts them)."""

    def __post_init__(self) -> None:
        check_config(self)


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
    fits = []
    for sense in (1.0, -1.0):
        to_axis = Rotation.align_vectors([sense * axis], [[0.0, 1.0, 0.0]])[0]
        for k in range(8):
            start = np.eye(4)
            start[:3, :3] = (Rotation.from_rotvec(axis * np.pi * k / 4) * to_axis).as_matrix()
            start[:3, 3] = centre - start[:3, :3] @ template.points.mean(axis=0)
            fits.append(
                reg.registration_icp(
                    source,
                    target,
                    0.01,
                    start,
                    reg.TransformationEstimationPointToPoint(),
                    reg.ICPConvergenceCriteria(max_iteration=iterations),
                )
            )
    best = min(fits, key=lambda fit: fit.inlier_rmse)  # min keeps the first of equal errors
    return np.asarray(best.transformation)


def align_with_prior(
    partial: np.ndarray,
    template: Template,
    completer,
    config: AlignConfig = AlignConfig(),
    seed: int = 0,
    source: str | Path | None = None,
) -> Alignment:
    """The pose the published labellers would likely give: ``completer`` (the learned completion,
    trained on their labels) completes the partial and the template is fitted to that whole berry;
    the pose is scored against the partial like any alignment, not refined on it (refinement
    moves it to the geometric fit, away from the labelling habits: docs/annotate.md)."""
    partial = check_berry_cloud(partial, source)
    completed = completer.complete([partial])[0]
    # At most 1024 of the completion's points: a denser completion poses the template no better
    # (16,384-point shape, published test labels: 1.67 mm on 1024 of them, 1.78 on all) and slower.
    pose = fit_to_complete(template, completed[:: max(1, len(completed) // 1024)])
    scored = align_template(
        partial, template, replace(config, refine_iterations=0, scale_mode="fixed"), seed, init=pose, source=source
    )
    return replace(scored, method=f"learned prior ({completer.name} completion, template fitted to it)")


def align_folder(
    src: str | Path,
    out: str | Path,
    config: AnnotateConfig,
    *,
    overwrite: bool = False,
    on_outcome: Callable[[Outcome], None] | None = None,
) -> StageRun[AlignSummary]:
    """Align the template to every partial cloud of ``src`` (a folder or one file).

    Writes ``OUT/<stem>.json`` (``transform``, ``scale``, scores, ``view``, ``method``, ``config``,
    ``seed``) and ``OUT/<stem>.npz`` (``src_pcd`` the partial, ``model_pcd_transformed`` the posed
    template, ``transform_gt`` the pose). Samples without a starting pose (``config.init``) are
    searched globally, or with the learned prior (:func:`align_with_prior`). The summary covers
    every sample aligned, in this run or before.
    """
    completer = None
    if config.prior == "learned":
        from stbtools.complete.learned import Learned
        from stbtools.data import labelling_prior_weights

        completer = Learned(labelling_prior_weights())  # the weights load once, before any sample
    template_file = template_path(config.template)
    template = load_template(template_file)
    init = Path(config.init) if config.init else None
    if init is not None and not init.exists():
        raise InputError("no such file or folder", init)
    samples = []
    for cloud in input_files(src, CLOUD_SUFFIXES, "partial clouds"):
        start = pose_file(init, cloud)
        samples.append(Sample(cloud.stem, (cloud, template_file) + ((start,) if start else ())))
    sources = [Path(src), template_file, *([init] if init else [])]
    folder = OutputFolder(out, ALIGN_STAGE, to_dict(config), overwrite, inputs=sources)
    align = config.align
    recorded = to_dict(align)  # what every sample's record says of the config: made once per batch

    def process(sample: Sample) -> list[str]:
        cloud = sample.inputs[0]
        pair, dropped_nan = read_partial_file(cloud)
        note(dropped_nan)
        partial = pair.partial
        pose = read_pose(sample.inputs[2], align.scale_mode != "fixed") if len(sample.inputs) > 2 else None
        if pose is None and completer is not None:
            alignment = align_with_prior(partial, template, completer, align, config.seed, source=cloud)
        else:
            alignment = align_template(partial, template, align, config.seed, pose, source=cloud)
        return write_alignment(folder.root, cloud, partial, alignment, template, config, recorded)

    outcomes = run_batch(samples, process, folder, on_outcome)
    records = [read_alignment_record(folder.root / f"{o.sample}.json") for o in outcomes if o.status != "failed"]
    return StageRun(outcomes, summarise_alignments(records, config.ambiguous_deg))


@dataclass(frozen=True)
class AlignSummary:
    """What an ``annotate align`` run gives: its records, the poses more ambiguous than the
    threshold (``ambiguous_deg``, degrees), and the visible-side Chamfer's median and worst
    (metres; None without records)."""

    records: list[AlignmentRecord]
    ambiguous: int
    ambiguous_deg: float
    chamfer_median_m: float | None
    chamfer_worst_m: float | None


def summarise_alignments(records: list[AlignmentRecord], ambiguous_deg: float) -> AlignSummary:
    chamfer = sorted(r.visible_chamfer_m for r in records)
    ambiguous = sum(r.ambiguity_rad > np.radians(ambiguous_deg) for r in records)
    middle, worst = (chamfer[len(chamfer) // 2], chamfer[-1]) if chamfer else (None, None)
    return AlignSummary(records, int(ambiguous), ambiguous_deg, middle, worst)


def write_alignment(
    root: Path,
    cloud: Path,
    partial: np.ndarray,
    alignment: Alignment,
    template: Template,
    config: AnnotateConfig,
    align_config: dict | None = None,
) -> list[str]:
    """Write ``<stem>.npz`` then ``<stem>.json`` into ``root``; returns their names.
    ``align_config`` is ``to_dict(config.align)``, when the caller has it already."""
    stem = cloud.stem
    write_pair(root / f"{stem}.npz", CompletionPair(partial, alignment.apply(template), alignment.transform))
    scores = alignment.as_dict()
    write_alignment_record(
        root / f"{stem}.json",
        AlignmentRecord(
            sample=stem,
            input=cloud.name,
            **scores,
            config=to_dict(config.align) if align_config is None else align_config,
            seed=config.seed,
        ),
    )
    return [f"{stem}.npz", f"{stem}.json"]


# --- annotate check ------------------------------------------------------------------------------


@dataclass(frozen=True)
class CheckConfig:
    """The `annotate check` stage: label review thresholds (defaults set on the published real
    labels: docs/annotate.md)."""

    max_partial_distance_m: float = 0.0035
    """Flag when the partial's mean distance to its ground truth exceeds this, metres."""
    near_m: float = 0.005
    """A partial point within this of the ground truth counts as on it, metres."""
    min_near_fraction: Annotated[float, FRACTION] = 0.8
    """Flag when fewer of the partial's points than this are on the ground truth, fraction."""
    max_free_space_violation: Annotated[float, FRACTION] = 0.35
    """Flag when more of the ground truth's camera-facing points than this lie in front of observed
    points (the label is too near the camera), fraction."""
    max_transform_error_m: float = 0.001
    """With a template given: flag when ``transform_gt`` applied to it misses the stored ground
    truth by more than this (mean point distance), metres."""
    template: str = ""
    """Template to check that transform_gt reproduces the ground truth (a shipped name or a file);
    empty: no such check."""
    max_ambiguity_deg: Annotated[float, Range(0.0, 180.0)] = 20.0
    """With ``annotate align`` output: flag a pose whose near-best axes lie more than this apart
    (its record's ``ambiguity_rad``), degrees; align's ``--ambiguous-deg`` by default."""

    def __post_init__(self) -> None:
        check_config(self)


def check_pair(
    pair: CompletionPair,
    config: CheckConfig = CheckConfig(),
    template: Template | None = None,
    source: str | Path | None = None,
) -> dict:
    """Review one label: distances, free-space violation, transform consistency, flag and reasons.

    Returns a JSON-ready dict: ``flagged``, ``reasons`` (list of str), ``partial_to_gt_mean_m``,
    ``partial_to_gt_p90_m``, ``near_fraction``, ``free_space_violation``, ``view``, and, with a
    template and a ``transform_gt``, ``transform_error_m``; where that is stale and the template's
    points correspond to the ground truth's, ``label_transform``: the pose that does put the
    template on the ground truth (Kabsch).
    """
    if pair.complete is None:
        raise InputError("no ground truth ('model_pcd_transformed') to check", source)
    partial = check_berry_cloud(pair.partial, source)
    gt = make_template(pair.complete, source=source)  # outward normals of the complete cloud
    # The partial's distances to the ground truth, in the ground truth's own tree, which the
    # alignment below uses too (any tree gives the same, exact distances).
    d_partial = gt.tree.query(partial)[0]
    record: dict[str, Any] = {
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
        reasons.append(
            f"partial is {1e3 * record['partial_to_gt_mean_m']:.1f} mm from the ground truth on average "
            f"(limit {1e3 * config.max_partial_distance_m:g} mm)"
        )
    if record["near_fraction"] < config.min_near_fraction:
        reasons.append(
            f"only {100 * record['near_fraction']:.0f} % of the partial lies within "
            f"{1e3 * config.near_m:g} mm of the ground truth"
        )
    if record["free_space_violation"] > config.max_free_space_violation:
        reasons.append(
            f"{100 * record['free_space_violation']:.0f} % of the ground truth's camera-facing side "
            "lies in front of observed points"
        )
    if template is not None and pair.transform is not None:
        moved = transform_points(pair.transform, template.points)
        if len(moved) == len(gt.points):
            error = float(np.linalg.norm(moved - gt.points, axis=1).mean())
        else:
            error = float(nearest_distances(moved, gt.points)[0].mean())  # template point to its nearest truth point
        record["transform_error_m"] = error
        if error > config.max_transform_error_m:
            reasons.append(f"transform_gt puts the template {1e3 * error:.1f} mm from the stored ground truth (stale)")
            if len(moved) == len(gt.points):  # the pose of the ground truth itself, which the review page edits
                record["label_transform"] = pose_from_pairs(template.points, pair.complete, source=source).tolist()
    record["flagged"] = bool(reasons)
    record["reasons"] = reasons
    return record


def _with_ambiguity(record: QARecord, alignment: AlignmentRecord, config: CheckConfig) -> QARecord:
    """``record`` of a pose that ``annotate align`` found, with its ambiguity, flagged over the limit."""
    degrees = float(np.degrees(alignment.ambiguity_rad))
    if degrees <= config.max_ambiguity_deg:
        return replace(record, ambiguity_rad=alignment.ambiguity_rad)
    reason = f"annotate align's pose is ambiguous: near-best axes {degrees:.0f} degrees apart (limit {config.max_ambiguity_deg:g})"  # fmt: skip
    return replace(record, ambiguity_rad=alignment.ambiguity_rad, flagged=True, reasons=[*record.reasons, reason])


def check_folder(
    src: str | Path,
    out: str | Path,
    config: CheckConfig = CheckConfig(),
    *,
    overwrite: bool = False,
    on_outcome: Callable[[Outcome], None] | None = None,
) -> StageRun[list[QARecord]]:
    """Review the labels of every ``.npz`` pair in ``src`` (published files or ``annotate
    align`` output, whose poses are flagged also when align found them ambiguous):
    ``OUT/qa/<stem>.json`` per sample (and a render of each flagged one), then ``OUT/qa.json``
    (every sample of this run's inputs), the review sheet ``OUT/qa.html`` and the review page."""
    from stbtools.report.plots import render_sample
    from stbtools.report.write import environment

    template_file = template_path(config.template) if config.template else None
    template = None if template_file is None else load_template(template_file)
    pairs = input_files(src, (".npz",), "completion pairs (.npz) to check")
    extra = () if template_file is None else (template_file,)
    # annotate align output: each pair's <stem>.json says how ambiguous its pose is
    src_folder = Path(src) if Path(src).is_dir() else Path(src).parent
    beside = {p: p.with_suffix(".json") for p in pairs if p.with_suffix(".json").is_file()}
    aligned = beside if folder_stage(src_folder) == ALIGN_STAGE else {}
    samples = [Sample(p.stem, (p, *extra, *((aligned[p],) if p in aligned else ()))) for p in pairs]
    folder = OutputFolder(
        out, "annotate-check", to_dict(config), overwrite, inputs=(Path(src), *extra), summaries=QA_FILES
    )
    page = environment(markdown=False).get_template("review.html.j2")  # before any work: jinja2 is installed

    def process(sample: Sample) -> list[str]:
        path = sample.inputs[0]
        pair = read_partial(path)
        record = QARecord(sample=sample.id, input=path.name, **check_pair(pair, config, template, path))
        if path in aligned:
            record = _with_ambiguity(record, read_alignment_record(aligned[path]), config)
        if pair.complete is not None:  # the pose the review page offers beside the label's
            fitted = refit(pair, path)
            shift = 1e3 * pose_change(fitted, pair.complete.mean(axis=0))[0]  # how far the fit moves the centre
            record = replace(record, fitted_transform=np.round(fitted, 9).tolist(), fitted_shift_mm=shift)
        written = []
        if record.flagged and pair.complete is not None:  # check_pair refused a pair without it
            render_sample(
                folder.root / "renders" / f"{sample.id}.png",
                sample.id,
                {"partial": pair.partial, "ground truth": pair.complete},
            )
            written.append(f"renders/{sample.id}.png")
        write_qa_record(folder.root / QA_FOLDER / f"{sample.id}.json", record)
        return [*written, f"{QA_FOLDER}/{sample.id}.json"]

    outcomes = run_batch(samples, process, folder, on_outcome)
    records = []
    for outcome in outcomes:
        if outcome.status == "failed":
            records.append(QARecord(outcome.sample, True, [f"could not be checked: {outcome.message}"]))
        else:
            record = read_qa_record(folder.root / QA_FOLDER / f"{outcome.sample}.json")
            records.append(replace(record, render=f"renders/{outcome.sample}.png") if record.flagged else record)
    write_qa(folder.root / QA_FILE, records)
    limits = {
        "distance_mm": f"{1e3 * config.max_partial_distance_m:g}",
        "near_pct": f"{100 * config.min_near_fraction:g}",
        "near_mm": f"{1e3 * config.near_m:g}",
        "free_space_pct": f"{100 * config.max_free_space_violation:g}",
    }
    sheet = page.render(records=records, flagged=[r for r in records if r.flagged], limits=limits)
    write_bytes(folder.root / "qa.html", sheet.encode())
    done = {s.id: read_partial(s.inputs[0]) for s, o in zip(samples, outcomes) if o.status != "failed"}
    write_review_page(folder.root / REVIEW_PAGE, records, done)
    return StageRun(outcomes, records)
