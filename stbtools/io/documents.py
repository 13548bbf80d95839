"""The JSON documents the stages write, one frozen dataclass and one ``read_``/``write_`` pair each
(as the BOP toolkit's ``inout.py`` has for each of its files), and the names of their files.

Stages and the CLI use these dataclasses, never the parsed dict. Every field keeps its on-disk
name (docs/formats.md). A reader checks each field's type, so a malformed document is one
:class:`InputError` naming the file and the field; keys a document does not declare are ignored
(a newer release's additions). Numbers stay as written (an integer is not turned into a float), so
that a document read and written again gives the same bytes.

Fields whose default is ``None`` are optional keys: absent on disk when ``None``. A field with the
``REST`` metadata holds the document's other keys (a metrics file's scores, a QA record's checks);
one with ``FLAT`` is a nested record written into its parent's keys (an attempt's verdict).
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from stbtools.errors import InputError
from stbtools.geometry import check_rigid
from stbtools.io.atomic import read_json, write_json

# File names of the stages' documents: the one place writers, readers, the report and the CLI take them from.
PLAN_FILE = "plan.json"  # plan: OUT[/<frame>]/plan.json; evaluate: OUT/<scene>/<condition>/<target>/plan.json
PLAN_VIEW_FILE = "plan.html"  # the 3-D view of a plan, beside its plan.json (stbtools.plan.view3d)
SUMMARY_FILE = "summary.json"  # plan, evaluate, run and the demo: OUT/summary.json
METRICS_FILE = "metrics.json"  # complete: OUT/metrics.json
SAMPLE_METRICS_SUFFIX = ".metrics.json"  # complete: OUT/<stem>.metrics.json
QA_FILE = "qa.json"  # annotate check: OUT/qa.json, and OUT/qa/<sample>.json per sample
QA_FOLDER = "qa"
CHANGES_FILE = "changes.json"  # annotate apply
DATASET_FILE = "dataset.json"  # synth scenes
SPLIT_FILE = "split.json"  # dataset split: the file named; dataset export: OUT/split.json
PCN_FILE = "PCN.json"  # dataset export --layout pcn
CAMERAS_FILE = "cameras.json"  # sfm and colmap: OUT/cameras.json
POSES_FILE = "poses.json"  # sfm and colmap: OUT/poses.json
INSTANCES_FILE = "instances.json"  # segment: OUT/<frame>/instances.json

REST = {"rest": True}
FLAT = {"flat": True}

D = TypeVar("D")


# --- the generic part: a dataclass from checked JSON, and back ------------------------------------


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _kind(hint: Any) -> str:
    return getattr(hint, "__name__", None) or str(hint).replace("typing.", "")


def _load(hint: Any, value: Any, path: Path, where: str) -> Any:
    """``value`` checked against the type ``hint`` (dataclasses built), else InputError at ``where``."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        (one,) = [a for a in args if a is not type(None)]
        return _load(one, value, path, where)
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise InputError(f"{where} must be an object", path)
        return _build(hint, value, path, where)  # type: ignore[arg-type]
    if origin in (list, tuple):
        if not isinstance(value, list):
            raise InputError(f"{where} must be a list", path)
        items = [_load(args[0], v, path, f"{where}[{n}]") for n, v in enumerate(value)]
        return items if origin is list else tuple(items)
    if origin is dict:
        if not isinstance(value, dict):
            raise InputError(f"{where} must be an object", path)
        return {k: _load(args[1], v, path, f"{where}.{k}") for k, v in value.items()}
    ok = {
        bool: isinstance(value, bool),
        int: isinstance(value, int) and not isinstance(value, bool),
        float: isinstance(value, (int, float)) and not isinstance(value, bool),
        str: isinstance(value, str),
    }
    if not ok.get(hint, False):
        raise InputError(f"{where} must be {'a number' if hint is float else _kind(hint)}, got {value!r:.40}", path)
    return value


def _build(cls: type[D], doc: dict, path: Path, where: str) -> D:
    hints, values, known = _hints(cls), {}, set()
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        if f.metadata.get("rest"):
            continue
        if f.metadata.get("flat"):
            (inner,) = [a for a in typing.get_args(hints[f.name]) if a is not type(None)]
            first = dataclasses.fields(inner)[0].name
            values[f.name] = _build(inner, doc, path, where) if first in doc else None
            known |= {g.name for g in dataclasses.fields(inner)}
            continue
        known.add(f.name)
        if f.name in doc:
            values[f.name] = _load(hints[f.name], doc[f.name], path, f"{where}.{f.name}".lstrip("."))
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise InputError(f"{where or 'the document'} has no '{f.name}'", path)
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        if f.metadata.get("rest"):
            (value_hint,) = typing.get_args(hints[f.name])[1:]
            rest = {k: v for k, v in doc.items() if k not in known}
            values[f.name] = _load(dict[str, value_hint], rest, path, where or "the document")  # type: ignore[valid-type]
    return cls(**values)


def as_json_value(value: Any) -> Any:
    """The JSON-ready form of a document (or a list of them), as its writer writes it (see the module docstring for optional, REST and FLAT fields)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        doc: dict[str, Any] = {}
        for f in dataclasses.fields(value):
            item = getattr(value, f.name)
            if f.metadata.get("rest") or f.metadata.get("flat"):
                doc |= as_json_value(item) if item is not None else {}
            elif item is not None or f.default is not None:
                doc[f.name] = as_json_value(item)
        return doc
    if isinstance(value, (list, tuple)):
        return [as_json_value(v) for v in value]
    if isinstance(value, dict):
        return {k: as_json_value(v) for k, v in value.items()}
    return value


def read_document(cls: type[D], path: str | Path) -> D:
    """The document at ``path`` as ``cls`` (for the io modules that own a document's dataclass)."""
    path = Path(path)
    doc = read_json(path)
    if not isinstance(doc, dict):
        raise InputError(f"not a {cls.__name__} document: expected a JSON object", path)
    return _build(cls, doc, path, "")


def _read_list(cls: type[D], path: str | Path) -> list[D]:
    path = Path(path)
    return _load(list[cls], read_json(path), path, "the document")  # type: ignore[valid-type]


# --- plan.json -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class OccupancyRecord:
    """The occupancy map a plan was made in: its voxels (after inflation), the observed ones, metres,
    and the obstacle points left out as beyond the workspace."""

    voxels: int
    observed_voxels: int
    voxel_size_m: float
    margin_m: float
    far_points: int = 0


@dataclass(frozen=True)
class SupportRecord:
    """A plane the arm stays on one side of: ``normal . x <= offset`` is free, base frame, metres."""

    name: str
    normal: list[float]
    offset: float


@dataclass(frozen=True)
class GraspRecord:
    """The chosen grasp: poses 4x4 row-major (base and camera frame), jaw opening, the berry's width
    across the jaws and the clearance to the nearest obstacle, metres."""

    pose_base: list[list[float]]
    pose_camera: list[list[float]]
    opening_m: float
    berry_width_m: float
    clearance_m: float


@dataclass(frozen=True)
class ObstaclesRecord:
    """An evaluation attempt's ``obstacles.npz`` and what it holds."""

    file: str
    berry_ids: list[int]
    target_voxels: int
    berry_voxels: int
    scene_voxels: int
    unknown_voxels: int | None = None
    """The unknown-space obstacle's voxels (its key ``unknown``, edge ``unknown_voxel_size_m``),
    where the plan kept out of unknown space."""


@dataclass(frozen=True)
class UnknownRecord:
    """The unknown space a plan was made with: ``mode`` 'obstacle' (kept out of, but for the
    target's own volume and shadow) or 'free'; with an obstacle its voxel edge, metres, and its
    voxels (in ``obstacles.npz`` of an evaluation)."""

    mode: str
    voxel_size_m: float | None = None
    voxels: int | None = None


@dataclass(frozen=True)
class Judgement:
    """The verdict on one executed plan (:mod:`stbtools.plan.judge`). ``hit_ids`` the non-target
    berries touched, ``hit_closing`` when only the closing jaws touched them; ``plant_parts`` the
    leaves and stems touched (names of the world's bodies), ``supports`` the rigid bodies touched;
    ``touched_target`` '' or where the target was touched ('transit', 'approach');
    ``centre_offset_m`` the true centre's distance from the TCP across the closing axis (rounded to
    a micrometre); ``cause`` why a plan that is no success failed ('' for a success)."""

    hit: bool
    hit_ids: tuple[int, ...]
    hit_parts: tuple[str, ...]
    hit_closing: bool
    plant_contact: bool
    plant_parts: tuple[str, ...]
    supports: tuple[str, ...]
    touched_target: str
    centre_offset_m: float
    success: bool
    cause: str
    hit_closing_ids: tuple[int, ...] | None = None
    """The berries of ``hit_ids`` touched only while the jaws closed (None in a verdict written
    before they were named)."""


@dataclass(frozen=True)
class JawPhase:
    """One phase of a plan's jaw schedule (:func:`stbtools.plan.planner.jaw_schedule`): ``phase``
    ('transit', 'pregrasp', 'approach' or 'closing'), the trajectory rows it spans (``first_row``
    to ``last_row``, inclusive) and the jaw opening at its start and end, metres. A phase that
    moves the arm holds one opening; one that changes the opening stays on one row."""

    phase: str
    first_row: int
    last_row: int
    opening_from_m: float
    opening_to_m: float


@dataclass(frozen=True)
class PlanDocument:
    """``plan.json``: one scene's plan (``status`` 'planned' or 'no_plan', with ``reason`` and its
    ``cause``), its collision checks, the map, the arm's mount and gripper; with a
    target its centre (base frame), with a grasp the grasp, with a plan the trajectory (k, 6)
    radians, the pre-grasp at row ``pregrasp_index``, and the ``jaws`` schedule along it. The plan stage adds the ``scene`` file and
    the ``occupancy_file``; an evaluation the ``scene`` name, ``condition``, ``obstacles``, the
    ``views`` (indices in the truth file's list) its clouds were perceived and fused from, the
    ``unknown`` space it was planned with, and the ``verdict``."""

    status: str
    reason: str
    cause: str
    target_id: int | None
    collision_checks: int
    grasp_candidates_tried: int
    occupancy: OccupancyRecord
    camera_to_base: list[list[float]]
    opening_max_m: float
    finger_length_m: float
    joints: list[str]
    supports: list[SupportRecord] | None = None
    scene_cloud_pushed: bool | None = None
    target_centre_base: list[float] | None = None
    grasp: GraspRecord | None = None
    trajectory_rad: list[list[float]] | None = None
    pregrasp_index: int | None = None
    jaws: list[JawPhase] | None = None
    scene: str | None = None
    occupancy_file: str | None = None
    condition: str | None = None
    obstacles: ObstaclesRecord | None = None
    views: list[int] | None = None
    unknown: UnknownRecord | None = None
    verdict: Judgement | None = None


def read_plan(path: str | Path) -> PlanDocument:
    return read_document(PlanDocument, path)


def write_plan(path: str | Path, plan: PlanDocument) -> None:
    write_json(path, as_json_value(plan))


# --- the plan stage's summary.json ---------------------------------------------------------------


@dataclass(frozen=True)
class PlanRow:
    """One frame of a plan run: its status, target, the trajectory's waypoints and why not."""

    frame: str
    status: str
    target_id: int | None
    waypoints: int
    reason: str


@dataclass(frozen=True)
class PlanSummary:
    """``summary.json`` of ``plan``: the frames with a trajectory, and every frame's row."""

    planned: int
    per_frame: list[PlanRow]


def read_plan_summary(path: str | Path) -> PlanSummary:
    return read_document(PlanSummary, path)


def write_plan_summary(path: str | Path, summary: PlanSummary) -> None:
    write_json(path, as_json_value(summary))


# --- evaluate: <scene>.json and summary.json -----------------------------------------------------


@dataclass(frozen=True)
class ReachRecord:
    """Whether a long search on the true geometry reaches a detection, why not, grasps tried."""

    reachable: bool
    reason: str
    grasps_tried: int
    by: str = ""
    """What shows it reachable: 'search' (the reach search found a grasp), 'witness: <condition>'
    (a condition's plan was judged a clean success, the search having found none), '' when not."""


@dataclass(frozen=True)
class Attempt:
    """One detection planned under one condition; a planned one carries its verdict (written into
    the attempt's keys, whose ``cause`` is then the verdict's)."""

    target_id: int
    reachable: bool
    planned: bool
    reason: str
    cause: str
    scene_cloud_pushed: bool
    collision_checks: int
    verdict: Judgement | None = field(default=None, metadata=FLAT)
    hit_cause: str | None = None
    """Why a hit hit (:data:`stbtools.plan.evaluate.HIT_CAUSES`): 'unseen' (a berry no view saw),
    'mapped' (a berry the map held, touched on the way in) or 'closing' (only neighbours the
    closing jaws caught); None without a hit."""


@dataclass(frozen=True)
class SceneEvaluation:
    """``<scene>.json`` of ``evaluate``: the scene's berries, detections and scene-cloud points,
    each detection's reachability (by id), each condition's attempts and its first pick (the
    detection the target rule picks first, None when none)."""

    scene: str
    berries: int
    detected: int
    scene_cloud_points: int
    reachable: dict[str, ReachRecord]
    conditions: dict[str, list[Attempt]]
    first_pick: dict[str, int | None]
    scene_sha256: str = ""
    """The hash of the scene's own files (``stbtools.batch.hash_inputs``: names and contents), so
    that ``report --baseline`` pairs a detection only with the same detection of the same scene;
    "" in records written before it."""


def scene_evaluation_file(scene: str) -> str:
    return f"{scene}.json"


def read_scene_evaluation(path: str | Path) -> SceneEvaluation:
    return read_document(SceneEvaluation, path)


def write_scene_evaluation(path: str | Path, record: SceneEvaluation) -> None:
    write_json(path, as_json_value(record))


@dataclass(frozen=True)
class ConditionSummary:
    """One condition over an evaluation's scenes (:func:`stbtools.plan.evaluate.summarise_attempts`):
    counts, the ratios of design section 5 (None where the denominator is 0), failures by cause,
    and the clean successes (no berry hit); planning times are in the batch log, which ``report`` reads."""

    detections: int
    reachable: int
    attempts: int
    successes: int
    successes_of_reachable: int
    hits: int
    leaf_stem_contacts: int
    support_contacts: int
    scene_cloud_pushed: int
    rho_a: float | None
    rho_s: float | None
    rho_s_over_rho_a: float | None
    rho_h: float | None
    reachable_fraction: float | None
    success_of_reachable: float | None
    failures: dict[str, int]
    first_picks: int
    first_pick_successes: int
    clean_successes: int | None = None
    """Successes that hit no berry (None in a summary written before they were counted)."""
    clean_successes_of_reachable: int | None = None
    rho_s_clean: float | None = None
    """clean_successes / detections."""
    reachable_by_search: int | None = None
    """The reachable detections the search found (the rest: a clean success as witness)."""
    hits_by_cause: dict[str, int] | None = None
    """The hits by their cause (:attr:`Attempt.hit_cause`)."""


@dataclass(frozen=True)
class Failure:
    """A sample that failed, and the one line saying why."""

    sample: str
    message: str


@dataclass(frozen=True)
class SceneFailure:
    """A scene an evaluation could not evaluate, and the one line saying why."""

    scene: str
    message: str


@dataclass(frozen=True)
class EvaluateSummary:
    """``summary.json`` of ``evaluate``: each condition's summary, the comparisons of the
    completed conditions with the partial ones (:func:`stbtools.plan.evaluate.compare_conditions`),
    the scenes evaluated, those that failed, and every scene's record."""

    conditions: dict[str, ConditionSummary]
    comparison: dict[str, Any]
    scenes: int
    failed: list[SceneFailure]
    per_scene: list[SceneEvaluation]


def read_evaluate_summary(path: str | Path) -> EvaluateSummary:
    return read_document(EvaluateSummary, path)


def write_evaluate_summary(path: str | Path, summary: EvaluateSummary) -> None:
    write_json(path, as_json_value(summary))


# --- run: summary.json ---------------------------------------------------------------------------


@dataclass(frozen=True)
class RunRow:
    """One frame of ``stbtools run``: its berries, the ripe ones, the target and whether it got a
    plan; for a scene of several registered views, the ``views`` (frame ids) fused for it."""

    frame: str
    berries: int
    ripe: int
    target_id: int | None
    planned: bool
    reason: str
    views: list[str] | None = None


@dataclass(frozen=True)
class RunSummary:
    """``summary.json`` of ``stbtools run``: the frames folder, where the masks came from, the
    completion method, the frames with a plan, every frame's row and the samples that failed."""

    frames: str
    masks: str
    method: str
    planned: int
    per_frame: list[RunRow]
    failed: list[Failure]


def read_run_summary(path: str | Path) -> RunSummary:
    return read_document(RunSummary, path)


def write_run_summary(path: str | Path, summary: RunSummary) -> None:
    write_json(path, as_json_value(summary))


# --- complete: <stem>.metrics.json and metrics.json ----------------------------------------------


@dataclass(frozen=True)
class SampleMetrics:
    """``<stem>.metrics.json``: one completion's scores against its ground truth, by name
    (:data:`stbtools.metrics.DEFINITIONS`; with sigma, :data:`~stbtools.complete.uncertainty.UNCERTAINTY_DEFINITIONS`)."""

    sample: str
    scores: dict[str, float] = field(default_factory=dict, metadata=REST)


def sample_metrics_file(stem: str) -> str:
    return f"{stem}{SAMPLE_METRICS_SUFFIX}"


def read_sample_metrics(path: str | Path) -> SampleMetrics:
    return read_document(SampleMetrics, path)


def write_sample_metrics(path: str | Path, metrics: SampleMetrics) -> None:
    write_json(path, as_json_value(metrics))


@dataclass(frozen=True)
class Statistic:
    """Mean, median and 90th percentile of one metric over samples."""

    mean: float
    median: float
    p90: float


@dataclass(frozen=True)
class MetricsSummary:
    """``metrics.json`` of ``complete``: the method, the samples scored, each metric's statistics,
    the definitions, every sample's scores, and the calibration of the completions' sigma (None
    without sigma: ``samples``, ``coverage_<level>`` and, from 3 samples, ``spearman_sigma_cd_l1``)."""

    method: str
    samples: int
    summary: dict[str, Statistic]
    definitions: dict[str, str]
    per_sample: list[SampleMetrics]
    uncertainty: dict[str, float] | None


def read_metrics(path: str | Path) -> MetricsSummary:
    return read_document(MetricsSummary, path)


def write_metrics(path: str | Path, metrics: MetricsSummary) -> None:
    write_json(path, as_json_value(metrics))


# --- annotate check: qa/<sample>.json and qa.json ------------------------------------------------


@dataclass(frozen=True)
class QARecord:
    """One label's review (``annotate check``; :func:`stbtools.annotate.check_pair` gives the
    checks): flagged or not and why, the pair file, the partial's mean and 90th-percentile distance
    to its ground truth (m), the share of it near the ground truth, the free-space violation, the
    view, with a template the stale-transform error (m) and, for a stale one, the pose that does put
    the template on the ground truth (``label_transform``, 4x4), for ``annotate align`` output the
    pose's ``ambiguity_rad`` (its record's), the fit's correction (4x4) and how far it moves the
    centre (mm), and the render of a flagged label. A sample that could not be
    checked has only ``sample``, ``flagged`` and ``reasons``."""

    sample: str
    flagged: bool
    reasons: list[str]
    input: str | None = None
    partial_to_gt_mean_m: float | None = None
    partial_to_gt_p90_m: float | None = None
    near_fraction: float | None = None
    free_space_violation: float | None = None
    view: str | None = None
    transform_error_m: float | None = None
    label_transform: list[list[float]] | None = None
    ambiguity_rad: float | None = None
    fitted_transform: list[list[float]] | None = None
    fitted_shift_mm: float | None = None
    render: str | None = None


def read_qa_record(path: str | Path) -> QARecord:
    return read_document(QARecord, path)


def write_qa_record(path: str | Path, record: QARecord) -> None:
    write_json(path, as_json_value(record))


def read_qa(path: str | Path) -> list[QARecord]:
    """``qa.json``: every label's :class:`QARecord`, failed ones included."""
    return _read_list(QARecord, path)


def write_qa(path: str | Path, records: list[QARecord]) -> None:
    write_json(path, as_json_value(records))


# --- annotate align: <stem>.json ---------------------------------------------------------------


@dataclass(frozen=True)
class AlignmentRecord:
    """``<stem>.json`` of ``annotate align``: the partial file, the pose (``transform``, 4x4
    template-to-camera, metres) and ``scale``, the scores (:class:`stbtools.align.Alignment`),
    the aligner's config and the seed. ``read_pose`` reads it as a starting pose."""

    sample: str
    input: str
    transform: list[list[float]]
    scale: float
    fit_residual_m: float
    visible_chamfer_m: float
    free_space_violation: float
    ambiguity_rad: float
    view: str
    method: str
    config: dict[str, Any]
    seed: int


def read_alignment_record(path: str | Path) -> AlignmentRecord:
    return read_document(AlignmentRecord, path)


def write_alignment_record(path: str | Path, record: AlignmentRecord) -> None:
    write_json(path, as_json_value(record))


# --- annotate apply: decisions.json and changes.json ---------------------------------------------

DECISIONS = ("accept", "reject", "fitted", "edited")


@dataclass(frozen=True)
class Decision:
    """A reviewer's decision on one sample (docs/formats.md): ``accept``, ``reject``, ``fitted``
    (with the fit's correction ``fitted_transform``, 4x4, rigid) or ``edited`` (with the pose the
    reviewer set, ``transform``: the new ``transform_gt``, 4x4 template-to-camera, rigid). A fitted
    or edited decision on a label whose ``transform_gt`` is stale carries ``label_transform``, the
    pose of its ground truth (``annotate check --template``'s): the decision corrects that pose."""

    sample: str
    decision: str
    fitted_transform: list[list[float]] | None = None
    transform: list[list[float]] | None = None
    label_transform: list[list[float]] | None = None


@dataclass(frozen=True)
class Decisions:
    """A review page's export: ``kind`` 'label-decisions' and the decisions."""

    kind: str
    decisions: list[Decision]


def read_decisions(path: str | Path) -> Decisions:
    """A review page's export; InputError for another kind of file, a decision outside
    :data:`DECISIONS`, a fitted one without a rigid ``fitted_transform``, an edited one without
    a rigid ``transform``, or two decisions for one sample."""
    path = Path(path)
    return parse_decisions(read_json(path), path)


def parse_decisions(doc: Any, path: Path) -> Decisions:
    """:func:`read_decisions` of a parsed document (a review server's POST); ``path`` names it."""
    if not isinstance(doc, dict) or doc.get("kind") != "label-decisions" or not isinstance(doc.get("decisions"), list):
        raise InputError("not a review page's decisions (kind 'label-decisions' with a list of decisions)", path)
    seen: set[str] = set()
    for n, item in enumerate(doc["decisions"]):
        if (
            not isinstance(item, dict)
            or not isinstance(item.get("sample"), str)
            or item.get("decision") not in DECISIONS
        ):
            raise InputError(f"decision {n} needs a sample name and a decision, one of {', '.join(DECISIONS)}", path)
        if item["sample"] in seen:  # which one the reviewer meant is not ours to guess
            raise InputError(f"two decisions for sample {ascii(item['sample'])}; keep one", path)
        seen.add(item["sample"])
        if item["decision"] == "fitted":
            check_rigid(item.get("fitted_transform"), f"decision {n}'s fitted_transform", path)
        if item["decision"] == "edited":
            check_rigid(item.get("transform"), f"decision {n}'s transform", path)
        if item.get("label_transform") is not None:
            check_rigid(item["label_transform"], f"decision {n}'s label_transform", path)
    return _build(Decisions, doc, path, "")


def write_decisions(path: str | Path, decisions: Decisions) -> None:
    write_json(path, as_json_value(decisions))


@dataclass(frozen=True)
class Change:
    """What ``annotate apply`` did to one sample: the decision, whether a reviewer made it, and for
    a fitted or edited one how far its ground truth moved (:func:`stbtools.review.pose_change`:
    its centre's shift, mm, and its rotation's angle, degrees)."""

    sample: str
    decision: str
    decided: bool
    moved_mm: float | None = None
    turned_deg: float | None = None


@dataclass(frozen=True)
class Changes:
    """``changes.json``: the decisions file applied and every sample's change."""

    decisions: str
    samples: list[Change]


def read_changes(path: str | Path) -> Changes:
    return read_document(Changes, path)


def write_changes(path: str | Path, changes: Changes) -> None:
    write_json(path, as_json_value(changes))


# --- synth scenes: dataset.json ------------------------------------------------------------------


@dataclass(frozen=True)
class SynthDataset:
    """``dataset.json`` of ``synth scenes``: the counts (scenes, berries, visible_berries, ripe,
    unripe, pairs, pairs_<split>), the pair files of each split, and the stage's config (its
    fields are the document's other keys)."""

    counts: dict[str, int]
    splits: dict[str, list[str]]
    config: dict[str, Any] = field(default_factory=dict, metadata=REST)


def read_synth_dataset(path: str | Path) -> SynthDataset:
    """The file, or a ``synth scenes`` output folder holding it."""
    path = Path(path)
    return read_document(SynthDataset, path / DATASET_FILE if path.is_dir() else path)


def write_synth_dataset(path: str | Path, dataset: SynthDataset) -> None:
    write_json(path, as_json_value(dataset))


# --- synth scenes: coco/<frame>.json and coco.json -----------------------------------------------

COCO_FILE = "coco.json"  # synth scenes: OUT/coco.json, every scene's; OUT/coco/<frame>.json, one scene's
COCO_FOLDER = "coco"


@dataclass(frozen=True)
class CocoImage:
    id: int
    file_name: str
    width: int
    height: int


@dataclass(frozen=True)
class CocoRle:
    """An uncompressed RLE mask: ``size`` [height, width], ``counts`` the runs down the columns,
    background first."""

    size: list[int]
    counts: list[int]


@dataclass(frozen=True)
class CocoAnnotation:
    """One berry's mask, its pixel count and its bounding box [x, y, w, h], pixels."""

    id: int
    image_id: int
    category_id: int
    iscrowd: int
    segmentation: CocoRle
    area: int
    bbox: list[int]


@dataclass(frozen=True)
class CocoCategory:
    id: int
    name: str
    supercategory: str


@dataclass(frozen=True)
class CocoDocument:
    """A COCO instance file as ``synth scenes`` writes it (RLE masks only; :mod:`stbtools.io.masks`
    reads any COCO file, polygons and scores included)."""

    images: list[CocoImage]
    annotations: list[CocoAnnotation]
    categories: list[CocoCategory]


def read_coco(path: str | Path) -> CocoDocument:
    return read_document(CocoDocument, path)


def write_coco(path: str | Path, coco: CocoDocument) -> None:
    write_json(path, as_json_value(coco))


# --- train: train-log.json and <weights>.calibration.json ----------------------------------------

TRAIN_LOG_FILE = "train-log.json"


@dataclass(frozen=True)
class CalibrationRecord:
    """How an uncertainty method's raw spread (mm) maps to sigma (mm) and sigma to the bound of
    each level (:class:`stbtools.complete.uncertainty.Calibration`), and what it was fitted on."""

    method: str
    floor_mm: float
    gain: float
    scale: float
    levels: tuple[float, ...]
    multipliers: tuple[float, ...]
    fitted_on: str = ""
    shape_prior: tuple[float, ...] = ()
    """``residual_point``: coefficients of the per-point prior over the canonical shape (empty: none)."""


def read_calibrations(path: str | Path) -> dict[str, CalibrationRecord]:
    """``<weights stem>.calibration.json``: the calibrations of a weights file, by uncertainty method."""
    path = Path(path)
    return _load(dict[str, CalibrationRecord], read_json(path), path, "calibrations")


def write_calibrations(path: str | Path, calibrations: Mapping[str, CalibrationRecord]) -> None:
    write_json(path, as_json_value(calibrations))


@dataclass(frozen=True)
class WeightsRecord:
    """A weights file and its SHA-256."""

    path: str
    sha256: str


@dataclass(frozen=True)
class EpochRecord:
    """One training epoch: the mean training and validation CD-L1 (mm; None without validation)
    and the seconds since training began."""

    epoch: int
    train_cd_l1_mm: float
    val_cd_l1_mm: float | None
    seconds: float


@dataclass(frozen=True)
class TrainLog:
    """``train-log.json`` of ``stbtools train``: the training and network configs, the seed, the
    weights it started from, the epoch kept and its validation CD-L1 (mm; None without
    validation), the pairs trained and validated on, those left out as mislabelled, the validation
    samples, every epoch (none for an ensemble: its members' logs have theirs), and the calibration of sigma fitted on the validation pairs (None
    without them)."""

    config: dict[str, Any]
    net: dict[str, Any]
    seed: int
    init_weights: WeightsRecord | None
    kept_epoch: int | None
    best_val_cd_l1_mm: float | None
    train_pairs: int
    val_pairs: int
    left_out_mislabelled: list[str]
    val_samples: list[str]
    history: list[EpochRecord]
    calibration: CalibrationRecord | None = None
    members: list[str] = field(default_factory=list)
    """An ensemble's (``stbtools train --ensemble``): each member's run folder, relative to the
    log's (its own log, weights and curve); empty for one network, whose ``history`` this is."""


def read_train_log(path: str | Path) -> TrainLog:
    return read_document(TrainLog, path)


def write_train_log(path: str | Path, log: TrainLog) -> None:
    write_json(path, as_json_value(log))


CROSS_VALIDATION_FILE = "cross-validation.json"


@dataclass(frozen=True)
class FoldScore:
    """One network of a cross-validation: trained on every fold but ``fold`` with ``seed``, its
    mean CD-L1 at the truth's size (mm) over the ``pairs`` of that fold."""

    fold: int
    seed: int
    pairs: int
    cd_l1_mm: float


@dataclass(frozen=True)
class PairedDifference:
    """A recipe minus the shipped one, network by network (the same fold and seed): the mean
    difference of CD-L1 (mm; negative: the recipe is better), its standard error over those
    networks (None with one), how many networks and in how many the recipe scored lower."""

    mean_mm: float
    standard_error_mm: float | None
    networks: int
    lower: int


@dataclass(frozen=True)
class RecipeScores:
    """A recipe's cross-validation: its configs, every network's score, the mean CD-L1 (mm) with
    its spread over folds (standard deviation of the per-fold means over seeds) and over seeds (of
    the per-seed means over folds; None with one), and its difference from the shipped recipe."""

    name: str
    config: dict[str, Any]
    net: dict[str, Any]
    scores: list[FoldScore]
    mean_cd_l1_mm: float
    fold_std_mm: float | None
    seed_std_mm: float | None
    against_shipped: PairedDifference | None = None
    extra_pairs: int = 0
    """Pairs the recipe also trained on in every fold and never scored (``train --folds --extra``)."""
    equal_steps: bool = False
    """Trained for as many optimiser steps as the shipped recipe on each fold, not as many epochs
    (``train --folds --equal-steps``)."""


@dataclass(frozen=True)
class CrossValidation:
    """``cross-validation.json`` of ``stbtools train --folds K``: the folds (seeded by
    ``fold_seed``; berries and scored pairs in each), the training seeds, the pairs left out as
    mislabelled (neither trained nor scored), and each recipe's scores, the shipped one first."""

    folds: int
    fold_seed: int
    seeds: list[int]
    fold_berries: list[int]
    fold_pairs: list[int]
    left_out_mislabelled: list[str]
    recipes: list[RecipeScores]


def read_cross_validation(path: str | Path) -> CrossValidation:
    return read_document(CrossValidation, path)


def write_cross_validation(path: str | Path, report: CrossValidation) -> None:
    write_json(path, as_json_value(report))


# --- report: report.json, and the demo's summary.json --------------------------------------------

REPORT_FILE = "report.json"


@dataclass(frozen=True)
class ReportDocument:
    """``report.json`` of ``stbtools report``: the results folder and the release, then each
    section as :func:`stbtools.report.assemble.assemble` gives it (provenance, datasets,
    completion, planning, plans, segmentation, qa, failures; the comparison with a ``baseline``; the
    ``figures``), the metric definitions, and the parts ``missing`` (each its ``path``, relative to
    the results folder, and the ``problem``)."""

    results: str
    stbtools_version: str
    provenance: list[dict[str, Any]]
    datasets: list[dict[str, Any]]
    completion: list[dict[str, Any]]
    planning: list[dict[str, Any]]
    plans: list[dict[str, Any]]
    qa: list[dict[str, Any]]
    failures: list[dict[str, Any]]
    definitions: dict[str, str]
    missing: list[dict[str, str]]
    baseline: dict[str, Any] | None
    figures: dict[str, str | None]
    segmentation: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    """The mask AP and AR of segment runs scored against a COCO truth (``mask-ap.json``); a report
    written before it had none."""


def read_report_document(path: str | Path) -> ReportDocument:
    return read_document(ReportDocument, path)


def write_report_document(path: str | Path, report: ReportDocument) -> None:
    write_json(path, as_json_value(report))


@dataclass(frozen=True)
class DemoSummary:
    """``summary.json`` of ``stbtools demo``: the seed, scenes and pairs made, each method's mean
    CD-L1 and CD-L1 at the truth's size (mm; None without samples), the frames planned of those
    run, each condition's planning summary, the samples that failed, the report's missing parts
    and the report's page."""

    seed: int
    scenes: int
    pairs: int
    completion_cd_l1_mm: dict[str, float | None]
    completion_cd_l1_fps_mm: dict[str, float | None]
    frames_planned: int
    frames: int
    planning: dict[str, ConditionSummary]
    failed_samples: list[str]
    missing: list[dict[str, str]]
    report: str


def read_demo_summary(path: str | Path) -> DemoSummary:
    return read_document(DemoSummary, path)


def write_demo_summary(path: str | Path, summary: DemoSummary) -> None:
    write_json(path, as_json_value(summary))


# --- dataset split: split.json; dataset export: split.json and PCN.json --------------------------

SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class Split:
    """``split.json``: the pair files of each split (paths relative to the folder split); a split
    by berry (``dataset split``) adds its ``seed``, the ``fractions`` of val and test and the
    number of ``berries``."""

    train: list[str] = field(default_factory=list)
    val: list[str] = field(default_factory=list)
    test: list[str] = field(default_factory=list)
    seed: int | None = None
    fractions: dict[str, float] | None = None
    berries: int | None = None


def read_split(path: str | Path) -> Split:
    """A split file; InputError when it lists none of the splits, or one that is not a list of paths."""
    path = Path(path)
    doc = read_json(path)
    if not isinstance(doc, dict) or not any(name in doc for name in SPLITS):
        raise InputError("not a split file: expected 'train', 'val' and 'test' lists of pair paths", path)
    return _build(Split, doc, path, "")


def write_split(path: str | Path, split: Split) -> None:
    write_json(path, as_json_value(split))


@dataclass(frozen=True)
class PcnCategory:
    """One category of ``PCN.json`` (the PCN / PoinTr layout's index): its id and name, and the
    model names of each split."""

    taxonomy_id: str
    taxonomy_name: str
    train: list[str]
    val: list[str]
    test: list[str]


def read_pcn(path: str | Path) -> list[PcnCategory]:
    return _read_list(PcnCategory, path)


def write_pcn(path: str | Path, categories: list[PcnCategory]) -> None:
    write_json(path, as_json_value(categories))


# --- sfm and colmap: cameras.json, poses.json and summary.json -----------------------------------


@dataclass(frozen=True)
class ColmapCamera:
    """One camera of a COLMAP model: its model name, image size and parameters (COLMAP's order),
    and the pinhole intrinsics they give, pixels."""

    model: str
    width: int
    height: int
    params: list[float]
    fx: float
    fy: float
    cx: float
    cy: float


def read_colmap_cameras(path: str | Path) -> dict[str, ColmapCamera]:
    """``cameras.json``: the model's cameras, by COLMAP camera id."""
    path = Path(path)
    return _load(dict[str, ColmapCamera], read_json(path), path, "cameras")


def write_colmap_cameras(path: str | Path, cameras: Mapping[str, ColmapCamera]) -> None:
    write_json(path, as_json_value(cameras))


@dataclass(frozen=True)
class ColmapImage:
    """One registered image: its file name, COLMAP ids and ``camera_to_world`` (4x4 row-major,
    model units; COLMAP's camera axes are OpenCV's)."""

    name: str
    image_id: int
    camera_id: int
    camera_to_world: list[list[float]]


@dataclass(frozen=True)
class ColmapPoses:
    """``poses.json``: the ``units`` of the translations (SfM has no metric scale) and every
    registered image, by image id."""

    units: str
    images: list[ColmapImage]


def read_colmap_poses(path: str | Path) -> ColmapPoses:
    return read_document(ColmapPoses, path)


def write_colmap_poses(path: str | Path, poses: ColmapPoses) -> None:
    write_json(path, as_json_value(poses))


@dataclass(frozen=True)
class ModelSummary:
    """``summary.json`` of ``sfm`` and ``colmap``: what a model holds, ``registered`` of
    ``images``, ``points`` 3D points, the mean reprojection error in pixels, and warnings worth a look."""

    images: int
    registered: int
    points: int
    mean_reprojection_error_px: float
    warnings: tuple[str, ...]


def read_model_summary(path: str | Path) -> ModelSummary:
    return read_document(ModelSummary, path)


def write_model_summary(path: str | Path, summary: ModelSummary) -> None:
    write_json(path, as_json_value(summary))


# --- segment: <frame>/instances.json -------------------------------------------------------------


@dataclass(frozen=True)
class InstanceRecord:
    """One berry the segment stage kept: its id, label, the detector's score and class name; with
    depth the ``points`` of its ``cloud`` file and their ``centroid_m`` (camera frame, metres);
    without depth its ``bbox_px`` [x, y, w, h], ``area_px`` and ``centroid_px`` [x, y], pixels;
    fused from several views (``stbtools run``), the ``views`` (frame ids) that detected it."""

    id: int
    label: str
    score: float
    class_name: str
    points: int | None = None
    centroid_m: list[float] | None = None
    cloud: str | None = None
    bbox_px: list[int] | None = None
    area_px: int | None = None
    centroid_px: list[float] | None = None
    views: list[str] | None = None


@dataclass(frozen=True)
class DroppedRecord:
    """A detection the segment stage dropped and why, with the ``cloud`` of the points under its
    mask when it has any (an obstacle the planner never targets)."""

    id: int
    label: str
    reason: str
    cloud: str | None = None


@dataclass(frozen=True)
class InstancesIndex:
    """``instances.json``: one frame's kept and dropped berries, ``depth`` False for the 2-D results
    of an RGB image (absent otherwise), and the ``scene_cloud`` file when the frame has one;
    fused from several registered views, the ``views`` (frame ids, view 0 first, whose camera
    frame the clouds are in) and view 0's ``camera_to_base`` where the views were posed in the
    arm's base frame. :func:`stbtools.io.scene.read_scene` reads it as a scene, clouds loaded."""

    frame: str
    instances: list[InstanceRecord]
    dropped: list[DroppedRecord]
    depth: bool | None = None
    scene_cloud: str | None = None
    views: list[str] | None = None
    camera_to_base: list[list[float]] | None = None


def read_instances(path: str | Path) -> InstancesIndex:
    return read_document(InstancesIndex, path)


def write_instances(path: str | Path, index: InstancesIndex) -> None:
    """Written after the clouds it lists, so that its presence means the frame is complete."""
    write_json(path, as_json_value(index))


# --- dataset validate: any document, by its name -------------------------------------------------

_READERS: dict[str, Any] = {
    PLAN_FILE: read_plan,
    METRICS_FILE: read_metrics,
    QA_FILE: read_qa,
    CHANGES_FILE: read_changes,
    DATASET_FILE: read_synth_dataset,
    COCO_FILE: read_coco,
    TRAIN_LOG_FILE: read_train_log,
    CROSS_VALIDATION_FILE: read_cross_validation,
    REPORT_FILE: read_report_document,
    SPLIT_FILE: read_split,
    PCN_FILE: read_pcn,
    CAMERAS_FILE: read_colmap_cameras,
    POSES_FILE: read_colmap_poses,
    INSTANCES_FILE: read_instances,
}


def check_document(path: str | Path) -> None:
    """InputError naming ``path`` unless it reads as the document its name says (its typed reader;
    a name several stages write, such as ``summary.json``, or none of theirs: as JSON)."""
    path = Path(path)
    if path.name.endswith(SAMPLE_METRICS_SUFFIX):
        read_sample_metrics(path)
    else:
        _READERS.get(path.name, read_json)(path)
