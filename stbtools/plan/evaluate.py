"""Offline grasp evaluation on scenes of known geometry: ``synth scenes`` output (CAD berries with
calyx and stem, leaves, the arm's mount and supports) or ellipsoid clusters (``synth clusters``).

Each scene's world is read as written (:mod:`stbtools.plan.world`) and its one view sensed as a
real capture is; a detected ripe berry is one detection. Before any planner runs, a long search on
the true geometry says whether the berry is **reachable** at all (:mod:`stbtools.plan.reach`).
Then each detection is planned from the start pose, every other detected berry and the sensed
scene cloud (leaves, stems) as obstacles, under each condition of :data:`CONDITIONS`:

- ``partial``: every detected berry's visible points; the grasp centres on the visible cap's
  centroid (the published "without completion" row);
- ``partial_centred``: the same clouds, the grasp centred one estimated radius behind the cap's
  centroid along the view ray (a fair centre without completion);
- ``completed``: every detected berry's visible points completed by the completion stage
  (its ``[complete]`` config), or the clouds of ``<completed>/<scene>/<id>.ply`` when given;
- ``completed_sigma``: the same completions with their per-point sigma: each completed cloud
  grown by ``plan.sigma_k`` sigma about its centroid, and where the targets are chosen, the surest
  of the nearly nearest preferred (``plan.sure_tolerance_m``); the completion must give sigma;
- ``completed_unknown``: the completions of ``completed``, with the space no view saw as an
  obstacle (:mod:`stbtools.plan.unknown`; the other conditions as ``unknown`` says, free by default);
- ``oracle``: the true surfaces of every berry, detected or not.

With several numbers of views (``views``, e.g. ``1,2,3``) each condition is evaluated at each,
named ``<condition>@<n>v`` (``completed@3v``); with one, by its name alone. A hit is counted by its
cause (:data:`HIT_CAUSES`): a berry that no view saw (no mask pixel), a berry the map held (seen)
touched on the way in, or only neighbours the closing jaws caught.

Every plan is judged on the true geometry (:mod:`stbtools.plan.judge`) and written with its
trajectory, grasp and obstacles to ``OUT/<scene>/<condition>/<target>/plan.json`` and
``obstacles.npz``, so that :func:`~stbtools.plan.judge.rejudge_folder` can judge it again. The
planner runs with budgets and no wall-clock limits: the same scenes and seed give the same
trajectories, verdicts and counts however many workers run them: every file is the same bytes, and
the timings (each attempt's ``<condition>/<target>/plan_s`` and ``collision_check_s``) are in the
batch log.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated, Literal

import numpy as np

from stbtools.batch import Outcome, OutputFolder, Sample, hash_inputs, note_timing, run_batch
from stbtools.complete import CompleteConfig, Completer, complete_with_sigma, make_completer
from stbtools.config import Range, check_config, to_dict
from stbtools.errors import ConfigError, InputError
from stbtools.geometry import transform_points
from stbtools.io.clouds import read_cloud, write_npz
from stbtools.io.documents import (
    PLAN_FILE,
    PLAN_VIEW_FILE,
    SUMMARY_FILE,
    Attempt,
    ConditionSummary,
    EvaluateSummary,
    Judgement,
    ObstaclesRecord,
    PlanDocument,
    ReachRecord,
    SceneEvaluation,
    SceneFailure,
    UnknownRecord,
    as_json_value,
    read_scene_evaluation,
    scene_evaluation_file,
    write_evaluate_summary,
    write_plan,
    write_scene_evaluation,
)
from stbtools.io.scene import Berry, Scene
from stbtools.metrics import mcnemar_p
from stbtools.plan.judge import JUDGED_CAUSES, JudgeConfig, judge_plan
from stbtools.plan.occupancy import OccupancyMap
from stbtools.plan.planner import PlanConfig, PlanResult, choose_target, make_robot, plan_scene
from stbtools.plan.reach import ReachConfig, reachable
from stbtools.plan.unknown import (
    UnknownConfig,
    berry_body,
    hidden_berry_space,
    unknown_obstacle,
    unknown_region,
    unknown_voxels,
)
from stbtools.plan.view3d import world_layers, write_plan_view
from stbtools.plan.world import Capture, SceneSource, World, find_scenes, load_world, sense
from stbtools.segment import SegmentConfig
from stbtools.stage import StageRun

# A condition is a name here, its berry clouds in `condition_scene` and its planner settings in
# `condition_plan`: a new one is added in those three places.
CONDITIONS = ("partial", "partial_centred", "completed", "completed_sigma", "completed_unknown", "oracle")
# The conditions that plan on completions (the same completions, with or without their sigma).
COMPLETED = ("completed", "completed_sigma", "completed_unknown")
# Why a hit hit, in the order they are judged (evaluate_scene's hit_cause).
HIT_CAUSES = ("unseen", "mapped", "closing")
OBSTACLES_FILE = "obstacles.npz"
# Every way a detection can end without a success, in the order the planner and the judge reach them.
CAUSES = ("no_grasp", "start_invalid", "unreachable", "no_ik", "no_path", *JUDGED_CAUSES)


@dataclass(frozen=True)
class EvaluateConfig:
    """Parameters of the offline grasp evaluation."""

    conditions: str = "auto"
    """Obstacle conditions to plan under, comma-separated (any of partial, partial_centred,
    completed, completed_sigma, completed_unknown, oracle); auto: all but completed_unknown,
    completed_sigma where the completion gives sigma ([complete] method learned; with a completed
    folder, name it to have it)."""
    judge: JudgeConfig = JudgeConfig()
    """How an executed plan is judged on the true geometry."""
    oracle_points: Annotated[int, Range(10, 1_000_000)] = 3000
    """Points sampled on each true surface for the oracle condition."""
    sensed: bool = True
    """Partials as a real capture makes them: the D435i model, then the segment stage's perception
    (False: the exact ray-cast surface, no noise; clusters only)."""
    completed: str = ""
    """Folder of completed clouds, <completed>/<scene>/<id>.ply (with a sigma_mm property for
    completed_sigma), for the completed conditions instead of completing the partials with the
    [complete] method; empty: complete them."""
    reach: ReachConfig = ReachConfig()
    """The budget of the reachability search on the true geometry."""
    segment: SegmentConfig = SegmentConfig()
    """Perception: the [segment] table of ``stbtools run``'s config (masks are the scenes' own)."""
    complete: CompleteConfig = CompleteConfig()
    """The completion of the completed conditions: the [complete] table of ``stbtools run``'s
    config (completed_sigma needs a method that gives sigma: learned); a berry it cannot complete
    (too few points) keeps its visible points, without sigma."""
    plan: PlanConfig = PlanConfig()
    """The planner: the [plan] table of ``stbtools run``'s config, the same in every condition
    (but where its grasp centres)."""
    views: str = "0"
    """Views of each scene perceived and fused (the first this many its truth file lists; 0: all),
    comma-separated numbers to evaluate every condition at each (1,2,3: <condition>@<n>v)."""
    unknown: UnknownConfig = UnknownConfig()
    """Space no view saw near the berries: an obstacle or free (every condition but oracle and
    completed_unknown, which always keeps out of it)."""
    html: Literal["none", "hits", "all"] = "none"
    """Write the 3-D view of each attempt (<scene>/<condition>/<target>/plan.html, one
    self-contained file of about 5 MB each): none, the hits only, or every planned attempt."""

    @property
    def view_counts(self) -> tuple[int, ...]:
        """The numbers of views evaluated, in the order given."""
        try:
            counts = tuple(int(v) for v in self.views.split(","))
        except ValueError:
            raise ConfigError(f"views must be comma-separated numbers of views, got {self.views!r}") from None
        return counts

    @property
    def condition_keys(self) -> tuple[str, ...]:
        """Every (condition, number of views) evaluated, by its name (:func:`condition_key`)."""
        counts = self.view_counts
        return tuple(condition_key(c, n, len(counts) > 1) for n in counts for c in self.condition_names)

    @property
    def condition_names(self) -> tuple[str, ...]:
        if self.conditions == "auto":
            # completed_unknown is named, not automatic: in dense trusses it blocks nearly every
            # grasp (docs/plan.md: 1 of 69 detections planned), and costs each attempt twice the time.
            return tuple(
                c
                for c in CONDITIONS
                if c != "completed_unknown" and (c != "completed_sigma" or self._completion_gives_sigma())
            )
        return tuple(c.strip() for c in self.conditions.split(",") if c.strip())

    def _completion_gives_sigma(self) -> bool:
        return not self.completed and self.complete.uncertainty_method() is not None

    def __post_init__(self) -> None:
        check_config(self)
        counts = self.view_counts
        if not counts or len(set(counts)) != len(counts) or not all(0 <= n <= 16 for n in counts):
            raise ConfigError(f"views must be distinct numbers of views from 0 (all) to 16, got {self.views!r}")
        unknown = [c for c in self.condition_names if c not in CONDITIONS]
        if unknown:
            raise ConfigError(f"unknown condition {unknown[0]!r} (known: {', '.join(CONDITIONS)})")
        if not self.condition_names:
            raise ConfigError("no condition to evaluate")
        if "completed_sigma" in self.condition_names and not self.completed and not self._completion_gives_sigma():
            raise ConfigError(
                f"the completed_sigma condition needs per-point sigma, which the completion method "
                f"{self.complete.method} does not give (learned does)"
            )
        if not self.plan.repeatable:
            raise ConfigError(
                "the evaluation plans without wall-clock limits, so that it is repeatable: leave "
                "--ik-time-s and --path-time-s at 0 (the restarts and --path-iterations bound the searches)"
            )


def condition_key(condition: str, views: int, several: bool) -> str:
    """The name a condition's results go by: ``<condition>@<views>v`` when ``several`` numbers of
    views are evaluated, else the condition's name."""
    return f"{condition}@{views}v" if several else condition


def split_key(key: str) -> tuple[str, int | None]:
    """A :func:`condition_key` as (condition, number of views, None when not named)."""
    condition, _, views = key.partition("@")
    return condition, int(views[:-1]) if views.endswith("v") and views[:-1].isdigit() else None


def condition_plan(condition: str, plan: PlanConfig) -> PlanConfig:
    """The planner's settings under a condition: the partial_centred grasp centres behind the cap."""
    return replace(plan, centre="cap") if condition == "partial_centred" else plan


def completions(
    world: World, capture: Capture, completed_dir: Path | None = None, completer: Completer | None = None
) -> dict[int, Berry]:
    """Every detected berry completed, by id: read from ``<completed_dir>/<scene>/<id>.ply`` (with
    its sigma_mm when the file has one), or made by ``completer`` (with sigma when it gives one); a
    berry the completer cannot take keeps its visible points, without sigma."""
    if completed_dir is not None:
        clouds = {i: read_cloud(completed_dir / world.name / f"{i:03d}.ply") for i in capture.visible}
        return {i: Berry(i, world.labels[i], c.points, c.sigma_mm) for i, c in clouds.items()}
    if completer is None:
        raise ConfigError("the completed conditions need a completer or a folder of completions")
    return {i: Berry(i, world.labels[i], *_complete_one(completer, v)) for i, v in capture.visible.items()}


def condition_scene(world: World, capture: Capture, condition: str, completed: dict[int, Berry] | None = None) -> Scene:
    """The planner's view of a scene under one condition: berry clouds and the sensed scene cloud
    (camera frame), and the arm's mount; the completed conditions take the scene's ``completed``
    berries (:func:`completions`), ``completed`` without their sigma, ``completed_sigma`` with it
    (ConfigError when none of them carries sigma)."""
    if condition == "oracle":
        berries = [Berry(i, world.labels[i], world.fruit[i]) for i in world.labels]
    elif condition in ("partial", "partial_centred"):
        berries = [Berry(i, world.labels[i], v) for i, v in capture.visible.items()]
    elif condition in COMPLETED and completed is not None:
        berries = list(completed.values())
        if condition != "completed_sigma":
            berries = [replace(b, sigma_mm=None) for b in berries]
        elif berries and all(b.sigma_mm is None for b in berries):
            raise ConfigError(
                f"scene {world.name}: the completed_sigma condition needs completions with per-point sigma, "
                "and none of them carries one (a geometric method, or clouds without a sigma_mm property)"
            )
    else:
        raise ConfigError(f"condition {condition!r} needs the scene's completions")
    if condition != "oracle":  # a berry seen but not detected stays an obstacle, as its points show it
        berries += [Berry(i, world.labels.get(i, "unripe"), v, detected=False) for i, v in capture.undetected.items()]
    return Scene(berries, world.camera_to_base, capture.rest)


def _complete_one(completer: Completer, partial: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    try:
        return complete_with_sigma(completer, [partial])[0]
    except InputError:  # too few points, or not one berry's worth: plan around what was seen
        return partial, None


def evaluate_scene(
    source: SceneSource,
    config: EvaluateConfig = EvaluateConfig(),
    completed_dir: Path | None = None,
    completer: Completer | None = None,
    out: Path | None = None,
    conditions: tuple[str, ...] = CONDITIONS,
) -> tuple[SceneEvaluation, list[str]]:
    """Every detection of one scene checked for reachability, planned and judged under each
    condition at each number of views (``config.view_counts``); returns the scene's record and the
    files written under ``out`` (each attempt's ``<scene>/<condition key>/<target>/plan.json`` and
    ``obstacles.npz``, and its ``plan.html`` as ``config.html`` says, relative to ``out``; none
    when ``out`` is None)."""
    world = load_world(source, config.oracle_points)
    counts = config.view_counts
    captures = {n: sense(source, world, config.segment, config.sensed, n) for n in counts}
    detected = {n: sorted(i for i in c.visible if world.labels[i] == "ripe") for n, c in captures.items()}
    targets = sorted(set().union(*detected.values()))
    reach = {t: reachable(world, t, config.plan, config.reach) for t in targets}
    record = SceneEvaluation(
        scene=source.name,
        berries=len(world.labels),
        detected=max(len(c.visible) for c in captures.values()),
        scene_cloud_points=max(len(c.rest) for c in captures.values()),
        reachable={
            str(t): ReachRecord(r.reachable, r.reason, r.tried, "search" if r.reachable else "")
            for t, r in reach.items()
        },
        conditions={},
        first_pick={},
        scene_sha256=hash_inputs(source.files),
    )
    if set(COMPLETED) & set(conditions) and completed_dir is None and completer is None:
        completer = make_completer(config.complete)
    written: list[str] = []
    for views in counts:
        capture = captures[views]
        keep_out = {c: c == "completed_unknown" or (c != "oracle" and config.unknown.obstacle(len(capture.views)))
                    for c in conditions}  # fmt: skip
        unseen = None
        if any(keep_out.values()) and capture.views:
            clouds = [transform_points(world.camera_to_base, c)
                      for c in [*capture.visible.values(), *capture.undetected.values()]]  # fmt: skip
            start = time.process_time()
            unseen = hidden_berry_space(
                unknown_voxels(capture.views, *unknown_region(clouds, config.unknown), config.unknown), config.unknown
            )
            note_timing(f"unknown_map@{views}v_cpu_s", time.process_time() - start)
        completed = completions(world, capture, completed_dir, completer) if set(COMPLETED) & set(conditions) else None
        for condition in conditions:
            key = condition_key(condition, views, len(counts) > 1)
            scene = condition_scene(world, capture, condition, completed)
            plan_config = condition_plan(condition, config.plan)
            robot = make_robot(scene, plan_config)
            # The detection the plan stage would pick first under this condition's clouds.
            first = choose_target(scene, plan_config, robot, set(detected[views]))
            record.first_pick[key] = None if first is None else scene.berries[first].id
            bodies, start = {}, time.process_time()
            if unseen is not None and keep_out[condition]:
                bodies = {b.id: berry_body(unseen, robot.to_base(b.points), config.unknown) for b in scene.berries}
                note_timing(f"{key}/bodies_cpu_s", time.process_time() - start)
            attempts = []
            for target_id in detected[views]:
                # The oracle knows each berry's true centre; the others estimate it from their clouds.
                centre = world.centre_base(target_id) if condition == "oracle" else None
                unknown, start = None, time.process_time()
                if unseen is not None and keep_out[condition]:
                    target = robot.to_base(next(b.points for b in scene.berries if b.id == target_id))
                    mapped = [body for i, body in bodies.items() if i != target_id]
                    unknown = unknown_obstacle(unseen, target, config.unknown, capture.views, mapped)
                plan = plan_scene(scene, plan_config, robot, target_id, world.supports, centre, unknown)
                # CPU time, which a loaded machine does not inflate: the target's unknown map and the plan.
                note_timing(f"{key}/{target_id:03d}/plan_cpu_s", time.process_time() - start)
                doc = replace(plan.document(robot), scene=source.name, condition=key,
                              views=list(range(len(capture.views))), unknown=_unknown_record(unknown))  # fmt: skip
                verdict = judge_plan(doc, world, config.judge) if plan.trajectory is not None else None
                doc = replace(doc, verdict=verdict)
                attempt = Attempt(
                    target_id=target_id,
                    reachable=reach[target_id].reachable,  # or a witness's, below
                    planned=plan.trajectory is not None,
                    reason=plan.reason,
                    cause=plan.cause if verdict is None else verdict.cause,
                    scene_cloud_pushed=bool(plan.obstacles and plan.obstacles.scene_pushed),
                    collision_checks=plan.checks,
                    verdict=verdict,
                    hit_cause=hit_cause(verdict, capture.masked),
                )
                note_timing(f"{key}/{target_id:03d}/plan_s", plan.timings_s["total"])
                note_timing(f"{key}/{target_id:03d}/collision_check_s", plan.check_s)
                if out is not None:
                    html = config.html == "all" or (config.html == "hits" and verdict is not None and verdict.hit)
                    written += _write_attempt(out, f"{source.name}/{key}/{target_id:03d}", doc, plan, scene,
                                              unknown, world if html and plan.trajectory is not None else None)  # fmt: skip
                attempts.append(attempt)
            record.conditions[key] = attempts
    _add_witnesses(record)
    return record, written


def hit_cause(verdict: Judgement | None, seen: frozenset[int]) -> str | None:
    """Why a verdict's hit hit (:data:`HIT_CAUSES`), given the berries ``seen`` (a mask pixel in
    a view): ``unseen`` when one of the berries hit is not among them, else ``closing`` when every
    berry hit was touched only while the jaws closed, else ``mapped``; None without a hit."""
    if verdict is None or not verdict.hit:
        return None
    if any(i not in seen for i in verdict.hit_ids):
        return "unseen"
    return "closing" if set(verdict.hit_ids) <= set(verdict.hit_closing_ids or ()) else "mapped"


def _unknown_record(unknown: OccupancyMap | None) -> UnknownRecord:
    if unknown is None:
        return UnknownRecord("free")
    return UnknownRecord("obstacle", unknown.voxel_size_m, len(unknown.voxels))


def _add_witnesses(record: SceneEvaluation) -> None:
    """Mark reachable every detection the search found unreachable that some condition grasped
    cleanly (judged a success hitting no berry on the true geometry: the attempt is the grasp the
    search missed), naming the first such condition, in every condition's attempts."""
    for key, reach in list(record.reachable.items()):
        if reach.reachable:
            continue
        witness = next(
            (c for c, rows in record.conditions.items() for a in rows if str(a.target_id) == key and _clean(a)), None
        )
        if witness is not None:
            record.reachable[key] = replace(reach, reachable=True, by=f"witness: {witness}")
            for condition, rows in record.conditions.items():
                record.conditions[condition] = [
                    replace(a, reachable=True) if str(a.target_id) == key else a for a in rows
                ]


def _clean(attempt: Attempt) -> bool:
    return attempt.verdict is not None and attempt.verdict.success and not attempt.verdict.hit


def _write_attempt(
    out: Path,
    folder: str,
    doc: PlanDocument,
    plan: PlanResult,
    scene: Scene,
    unknown: OccupancyMap | None = None,
    world: World | None = None,
) -> list[str]:
    """Write one attempt's plan.json and obstacles.npz (the observed voxels of its maps, int16
    voxel indices: the maps are these inflated by the margin; and its unknown-space obstacle where
    it had one), and with a ``world`` its 3-D view (plan.html)."""
    voxels = plan.obstacles
    assert voxels is not None  # every plan with a target records its maps
    berry_ids = [b.id for b in scene.berries if b.id != plan.target_id]
    obstacles = ObstaclesRecord(OBSTACLES_FILE, berry_ids, len(voxels.target), len(voxels.berries), len(voxels.scene),
                                None if unknown is None else len(unknown.voxels))  # fmt: skip
    doc = replace(doc, obstacles=obstacles)
    arrays = {k: v.astype(np.int16) if v.ndim else v for k, v in voxels.arrays().items()}
    if unknown is not None:
        arrays |= {
            "unknown": unknown.voxels.astype(np.int16),
            "unknown_voxel_size_m": np.asarray(unknown.voxel_size_m, np.float64),
        }
    write_npz(out / folder / OBSTACLES_FILE, arrays)
    write_plan(out / folder / PLAN_FILE, doc)
    written = [f"{folder}/{OBSTACLES_FILE}", f"{folder}/{PLAN_FILE}"]
    if world is not None:
        hits = doc.verdict.hit_ids if doc.verdict is not None else ()
        write_plan_view(out / folder / PLAN_VIEW_FILE, doc, world_layers(world, doc.target_id, hits), arrays)
        written.append(f"{folder}/{PLAN_VIEW_FILE}")
    return written


def summarise_attempts(scenes: list[dict], conditions: tuple[str, ...]) -> dict:
    """Per condition: counts, rho_a, rho_s, rho_s_over_rho_a, rho_h (design section 5), the clean
    successes (a success hitting no berry) and rho_s_clean, the reachable detections (and those
    the search found, not a witness) and the successes and clean successes among them, contacts
    with leaves and stems and with supports, every failure by cause (:data:`CAUSES`), and
    ``first_pick_successes`` of ``first_picks``: the scenes whose target rule's first pick (the
    scene record's ``first_pick``) succeeded; and the hits by cause (:data:`HIT_CAUSES`)."""

    def clean(a: dict) -> bool:
        return a.get("success", False) and not a.get("hit", False)

    summary = {}
    for condition in conditions:
        records = [a for s in scenes for a in s["conditions"].get(condition, [])]
        detections = len(records)
        attempts = sum(a.get("planned", False) for a in records)
        successes = sum(a.get("success", False) for a in records)
        cleanly = sum(map(clean, records))
        hits = sum(a.get("hit", False) for a in records)
        reach = [a for a in records if a.get("reachable") is True]
        searched = sum(
            s.get("reachable", {}).get(str(a.get("target_id")), {}).get("by") == "search"
            for s in scenes
            for a in s["conditions"].get(condition, [])
        )
        failures = {cause: 0 for cause in CAUSES}
        for a in records:
            if not a.get("success", False):
                cause = a.get("cause") or "unknown"
                failures[cause] = failures.get(cause, 0) + 1
        # The attempt on the detection each scene's target rule picks first (where recorded).
        picks = [(s["first_pick"][condition], s["conditions"].get(condition, [])) for s in scenes
                 if s.get("first_pick", {}).get(condition) is not None]  # fmt: skip
        first = [any(a.get("target_id") == t and a.get("success", False) for a in rows) for t, rows in picks]
        summary[condition] = {
            "detections": detections,
            "reachable": len(reach),
            "attempts": attempts,
            "successes": successes,
            "clean_successes": cleanly,
            "successes_of_reachable": sum(a.get("success", False) for a in reach),
            "clean_successes_of_reachable": sum(map(clean, reach)),
            "reachable_by_search": searched,
            "hits": hits,
            "hits_by_cause": {cause: sum(a.get("hit_cause") == cause for a in records) for cause in HIT_CAUSES},
            "leaf_stem_contacts": sum(a.get("plant_contact", False) for a in records),
            "support_contacts": sum(bool(a.get("supports")) for a in records),
            "scene_cloud_pushed": sum(a.get("scene_cloud_pushed", False) for a in records),
            "rho_a": _ratio(attempts, detections),
            "rho_s": _ratio(successes, detections),
            "rho_s_clean": _ratio(cleanly, detections),
            "rho_s_over_rho_a": _ratio(successes, attempts),
            "rho_h": _ratio(hits, attempts),
            "reachable_fraction": _ratio(len(reach), detections),
            "success_of_reachable": _ratio(sum(a.get("success", False) for a in reach), len(reach)),
            "failures": failures,
            "first_picks": len(first),
            "first_pick_successes": sum(first),
        }
    return summary


def detection_outcomes(scenes: list[dict], condition: str) -> dict[str, dict[str, bool]]:
    """Each detection's outcome under ``condition`` (scene records as :func:`summarise_attempts`
    reads them): ``<scene>/<target>`` -> ``success`` and ``clean`` (a success hitting no berry)."""
    return {
        f"{s['scene']}/{a['target_id']}": {
            "success": bool(a.get("success")),
            "clean": bool(a.get("success")) and not a.get("hit"),
        }
        for s in scenes
        for a in s["conditions"].get(condition, [])
        if a.get("target_id") is not None and a["target_id"] >= 0
    }


def paired_outcomes(
    first: dict[str, dict[str, bool]],
    second: dict[str, dict[str, bool]],
    keys: list[str],
    names: tuple[str, str] = ("first_only", "second_only"),
) -> dict:
    """Two runs of the same detections ``keys`` (:func:`detection_outcomes`), per outcome
    (``success``, ``clean``): how many detections succeeded in one alone (under ``names``) and
    the exact McNemar p-value, whether they differ on the same detections (their rates alone
    cannot say: most detections succeed or fail under both)."""
    out = {}
    for outcome in ("success", "clean"):
        only_first = sum(first[k][outcome] and not second[k][outcome] for k in keys)
        only_second = sum(second[k][outcome] and not first[k][outcome] for k in keys)
        out[outcome] = {names[0]: only_first, names[1]: only_second, "p_value": mcnemar_p(only_first, only_second)}
    return out


def compare_conditions(summary: dict, scenes: list[dict] | None = None) -> dict:
    """The issue's comparisons where the conditions are there, at each number of views: each
    completed condition's hit rate over each partial variant's, and its success rate against the
    better partial variant's, under keys named by the condition keys (``better_partial`` with one
    number of views, ``better_partial@3v`` with several); with the ``scenes`` (as
    :func:`summarise_attempts` reads them) also each completed condition paired with the better
    partial variant on the same detections (``paired_<condition>``: that ``partial``, the
    ``detections`` and :func:`paired_outcomes`)."""
    out: dict = {}
    for suffix in dict.fromkeys(k[len(split_key(k)[0]) :] for k in summary):
        rows = {split_key(k)[0]: summary[k] for k in summary if k[len(split_key(k)[0]) :] == suffix}
        present = [name for name in COMPLETED if name in rows]
        if not {"partial", "partial_centred"} <= set(rows) or not present:
            continue
        partials = {name: rows[name] for name in ("partial", "partial_centred")}
        better = max(partials, key=lambda n: (partials[n]["rho_s"] or 0.0, n == "partial_centred"))
        out[f"better_partial{suffix}"] = f"{better}{suffix}"
        out[f"better_partial_rho_s{suffix}"] = partials[better]["rho_s"]
        for name in present:
            row = rows[name]
            out[f"{name}{suffix}_rho_s"] = row["rho_s"]
            out[f"{name}{suffix}_succeeds_at_least_as_often"] = (row["rho_s"] or 0.0) >= (
                partials[better]["rho_s"] or 0.0
            )
            for partial, base in partials.items():
                out[f"hit_rate_ratio_{name}{suffix}_over_{partial}{suffix}"] = _ratio_of(row["rho_h"], base["rho_h"])
            if scenes is not None:
                completed = detection_outcomes(scenes, f"{name}{suffix}")
                partial_outcomes = detection_outcomes(scenes, f"{better}{suffix}")
                keys = [k for k in completed if k in partial_outcomes]
                out[f"paired_{name}{suffix}"] = {
                    "partial": f"{better}{suffix}",
                    "detections": len(keys),
                    **paired_outcomes(completed, partial_outcomes, keys, ("completed_only", "partial_only")),
                }
    return out


def _ratio(a: int, b: int) -> float | None:
    return round(a / b, 6) if b else None


def _ratio_of(a: float | None, b: float | None) -> float | None:
    return None if a is None or not b else round(a / b, 6)


def evaluate_folder(
    src: str | Path,
    out: str | Path,
    config: EvaluateConfig = EvaluateConfig(),
    *,
    overwrite: bool = False,
    on_outcome: Callable[[Outcome], None] | None = None,
) -> StageRun[EvaluateSummary]:
    """Evaluate every scene of ``src`` (a ``synth scenes`` output or a folder of cluster scenes):
    ``out/<scene>.json`` per scene (every attempt's record), its attempts' plans under
    ``out/<scene>/``, and ``out/summary.json`` (:func:`summarise_attempts` per condition over this
    run's scenes, :func:`compare_conditions`, the scenes that failed and why). A bad scene (missing
    truth, a broken stage, NaN, a non-rigid transform, no ripe berry) is recorded as failed, with
    one line naming its file, and the batch goes on."""
    src = Path(src)
    sources = find_scenes(src)
    completed = Path(config.completed) if config.completed else None
    if completed is not None and not completed.is_dir():
        raise InputError("completed-clouds folder not found", completed)
    # The weights load once, before any scene.
    wanted = completed is None and bool(set(COMPLETED) & set(config.condition_names))
    completer = make_completer(config.complete) if wanted else None
    # The condition keys (a condition at a number of views), a list, as the report reads it.
    settings = to_dict(config) | {"conditions": list(config.condition_keys)}
    inputs = (src,) if completed is None else (src, completed)
    output = OutputFolder(out, "plan-evaluate", settings, overwrite, inputs=inputs, summaries=(SUMMARY_FILE,))
    by_name = {s.name: s for s in sources}

    def process(sample: Sample) -> list[str]:
        record, written = evaluate_scene(
            by_name[sample.id], config, completed, completer, output.root, config.condition_names
        )
        write_scene_evaluation(output.root / scene_evaluation_file(sample.id), record)
        return [*written, scene_evaluation_file(sample.id)]

    samples = [Sample(s.name, s.files + _completed_files(completed, s.name)) for s in sources]
    outcomes = run_batch(samples, process, output, on_outcome)
    done = [
        read_scene_evaluation(output.root / scene_evaluation_file(o.sample)) for o in outcomes if o.status != "failed"
    ]
    scenes = [as_json_value(d) for d in done]
    conditions = summarise_attempts(scenes, config.condition_keys)
    summary = EvaluateSummary(
        conditions={name: ConditionSummary(**row) for name, row in conditions.items()},
        comparison=compare_conditions(conditions, scenes),
        scenes=len(done),
        failed=[SceneFailure(o.sample, o.message) for o in outcomes if o.status == "failed"],
        per_scene=done,
    )
    write_evaluate_summary(output.root / SUMMARY_FILE, summary)
    return StageRun(outcomes, summary)


def _completed_files(completed: Path | None, scene: str) -> tuple[Path, ...]:
    return () if completed is None else tuple(sorted((completed / scene).glob("*.ply")))
