"""Offline grasp evaluation on scenes of known geometry: dense clusters of ellipsoid berries.

Each scene folder holds ``truth.json`` (the berries as ellipsoids, camera frame, and the camera).
One capture is ray-cast from it; a berry with at least ``min_pixels`` visible pixels is detected,
and each detected ripe berry is one attempt target, planned from the start pose with every other
detected berry as an obstacle, under three obstacle conditions:

- ``partial``: the camera-visible points of each berry (the published "without completion" row);
- ``completed``: each detected berry's visible points completed by the completion stage
  (``completion_method``, the default method unless set), or clouds read from a folder,
  ``<completed>/<scene>/<id>.ply``, when one is given;
- ``oracle``: the true surfaces (every berry, detected or not).

Judged against the true ellipsoids, never against the clouds the planner used: a **hit** when an
arm cylinder or gripper box touches a non-target berry anywhere along the executed trajectory
(sampled so that no joint moves more than ``judge_step_rad`` between samples) or while the jaws
close on the target at the end (opening sampled every ``closing_step_m``); a **success** when
no part of the gripper or arm touches the target before the jaws close (it would be pushed away),
and the target's true centre lies within ``centre_tolerance_m`` of the TCP across the jaws'
closing axis (along the approach and along the fingers' height).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np

from stbtools.batch import Outcome, OutputFolder, Sample, run_batch
from stbtools.complete import CompleteConfig, Completer, Method, make_completer
from stbtools.config import POSITIVE, Range, check_config, to_dict
from stbtools.errors import ConfigError, InputError
from stbtools.io.atomic import read_json, write_json
from stbtools.io.clouds import read_cloud
from stbtools.io.scene import Berry, Scene
from stbtools.io.truth import TRUTH_FILE, TruthScene, read_truth
from stbtools.optional import require
from stbtools.plan.collision import CollisionChecker, Obstacle, densify
from stbtools.plan.planner import PlanConfig, PlanResult, make_robot, plan_scene
from stbtools.plan.robot import Z1
from stbtools.synth.ellipsoid_scenes import MIN_PIXELS, visible_points

CONDITIONS = ("partial", "completed", "oracle")
SUMMARY = "summary.json"


@dataclass(frozen=True)
class EvaluateConfig:
    """Parameters of the offline grasp evaluation."""

    centre_tolerance_m: Annotated[float, POSITIVE] = 0.01
    """Largest distance of the target's true centre from the TCP across the closing axis, metres."""
    judge_step_rad: Annotated[float, Range(0, 0.5, open_low=True)] = 0.005
    """Largest joint motion between the trajectory samples judged for contact, radians."""
    closing_step_m: Annotated[float, Range(0, 0.05, open_low=True)] = 0.001
    """Largest change of the jaw opening between the closing samples judged for contact, metres."""
    min_pixels: int = MIN_PIXELS
    """Visible pixels a berry needs to count as detected."""
    oracle_points: Annotated[int, Range(10, 1_000_000)] = 3000
    """Points sampled on each true surface for the oracle condition."""
    sensed: bool = True
    """Partials as a real capture makes them: the D435i model, then the denoise and segment stages
    (False: the exact ray-cast surface, no noise)."""
    completion_method: Method = "learned"
    """Completion method of the completed condition (see ``stbtools complete``); a berry it cannot
    complete (too few points) keeps its visible points."""
    completed: str = ""
    """Folder of completed clouds, <completed>/<scene>/<id>.ply, for the completed condition
    instead of completing the partials with completion_method; empty: complete them."""
    plan: PlanConfig = PlanConfig()
    """The planner's parameters, the same in every condition."""

    def __post_init__(self) -> None:
        check_config(self)


def _label(truth: TruthScene, berry_id: int) -> str:
    return truth.berries[truth.ids.index(berry_id)].kind


# --- judging -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Judgement:
    """``hit``: the path touched a non-target berry (``hit_ids``); ``success``: the grasp closes on
    the true target; ``touched_target`` and ``centre_offset_m`` say why not; ``hit_closing`` when
    only the closing jaws touched a non-target berry."""

    hit: bool
    hit_ids: tuple[int, ...]
    success: bool
    touched_target: bool
    centre_offset_m: float
    hit_closing: bool = False
    """A non-target berry touched only by the closing jaws (not on the way in)."""


def judge(robot: Z1, truth: TruthScene, target_id: int, plan: PlanResult, config: EvaluateConfig) -> Judgement:
    """Judge an executed plan against the true ellipsoids (see the module docstring)."""
    grasp, trajectory = plan.grasp, plan.trajectory
    if grasp is None or trajectory is None:
        raise InputError(f"no plan to judge for berry {target_id}: {plan.reason}")
    coal = require("coal", "plan")
    base = robot.camera_to_base
    obstacles = []
    for berry_id, berry in zip(truth.ids, truth.berries):
        pose = np.eye(4)
        pose[:3, :3] = base[:3, :3] @ berry.rotation
        pose[:3, 3] = base[:3, :3] @ berry.centre_m + base[:3, 3]
        obstacles.append(Obstacle(f"berry {berry_id}", coal.Ellipsoid(*berry.semi_axes_m), pose))
    checker = CollisionChecker(robot, obstacles, self_collision=False)
    checker.set_opening(grasp.opening_m)

    def touching(q: np.ndarray) -> set[int]:
        return {int(pair.rsplit(" ", 1)[1]) for pair in checker.collisions(q)}

    moving = set().union(*(touching(q) for q in densify(trajectory, config.judge_step_rad)))
    touched = target_id in moving
    tcp = robot.tcp_pose(trajectory[-1])
    target = truth.berries[truth.ids.index(target_id)]
    offset = (base[:3, :3] @ target.centre_m + base[:3, 3] - tcp[:3, 3]) @ tcp[:3, :3]
    across = float(np.hypot(offset[0], offset[2]))  # along the approach and the fingers' height
    # The jaws then close until they hold the true target (its extent along the closing axis y,
    # centred between them); the fingers sweep the gap, so a neighbour between them is squeezed.
    shape = tcp[:3, :3].T @ base[:3, :3] @ target.rotation * target.semi_axes_m
    held = min(2 * float(np.linalg.norm(shape[1])), grasp.opening_m)
    steps = max(int(np.ceil((grasp.opening_m - held) / config.closing_step_m)), 1)
    closing: set[int] = set()
    for opening in np.linspace(grasp.opening_m, held, steps + 1)[1:]:
        checker.set_opening(opening)
        closing |= touching(trajectory[-1])
    hit_ids = sorted((moving | closing) - {target_id})
    success = not touched and across <= config.centre_tolerance_m
    return Judgement(bool(hit_ids), tuple(hit_ids), success, touched, across, bool(closing - moving - {target_id}))


# --- the experiment ------------------------------------------------------------------------------


def condition_scene(
    truth: TruthScene,
    condition: str,
    visible: dict[int, np.ndarray],
    config: EvaluateConfig,
    completed_dir: Path | None,
    completer: Completer | None = None,
) -> Scene:
    """The planner's view of a scene under one obstacle condition (camera-frame clouds)."""
    known = [(i, b) for i, b in zip(truth.ids, truth.berries) if condition == "oracle" or i in visible]
    if condition == "oracle":
        clouds = [b.surface_points(config.oracle_points) for _, b in known]
    elif condition == "partial":
        clouds = [visible[i] for i, _ in known]  # the planner knows only the detected berries
    elif completed_dir is not None:
        clouds = [read_cloud(completed_dir / truth.name / f"{i:03d}.ply").points for i, _ in known]
    elif completer is not None:
        clouds = [_complete_one(completer, visible[i]) for i, _ in known]
    else:
        raise ConfigError(f"condition {condition!r} needs a completer or a folder of completions")
    return Scene([Berry(i, b.kind, c) for (i, b), c in zip(known, clouds)], truth.camera_to_base, np.empty((0, 3)))


def _complete_one(completer: Completer, partial: np.ndarray) -> np.ndarray:
    try:
        return completer.complete([partial])[0]
    except InputError:  # too few points, or not one berry's worth: plan around what was seen
        return partial


def evaluate_scene(
    truth: TruthScene,
    config: EvaluateConfig = EvaluateConfig(),
    conditions: tuple[str, ...] = CONDITIONS,
    completed_dir: Path | None = None,
    completer: Completer | None = None,
) -> dict:
    """Every detected ripe berry of one scene planned and judged under each condition."""
    plan_config = config.plan
    visible = visible_points(truth, config.min_pixels, config.sensed)
    targets = [i for i in visible if _label(truth, i) == "ripe"]
    out: dict = {"scene": truth.name, "berries": len(truth.berries), "detected": len(visible), "conditions": {}}
    if "completed" in conditions and completed_dir is None and completer is None:
        completer = make_completer(CompleteConfig(config.completion_method))
    for condition in conditions:
        scene = condition_scene(truth, condition, visible, config, completed_dir, completer)
        robot = make_robot(scene, plan_config)
        attempts = []
        for target_id in targets:
            plan = plan_scene(scene, plan_config, robot, target_id=target_id)
            record = {
                "target_id": target_id,
                "planned": plan.trajectory is not None,
                "reason": plan.reason,
                "plan_s": round(plan.timings_s["total"], 6),
                "collision_checks": plan.checks,
            }
            if plan.trajectory is not None:
                verdict = judge(robot, truth, target_id, plan, config)
                record.update(
                    hit=verdict.hit,
                    hit_ids=list(verdict.hit_ids),
                    success=verdict.success,
                    touched_target=verdict.touched_target,
                    hit_closing=verdict.hit_closing,
                    centre_offset_m=round(verdict.centre_offset_m, 6),
                )
            attempts.append(record)
        out["conditions"][condition] = attempts
    return out


def summarise_attempts(scenes: list[dict], conditions: tuple[str, ...]) -> dict:
    """Per condition: counts and rho_a, rho_s, rho_s_over_rho_a, rho_h (design section 5)."""
    summary = {}
    for condition in conditions:
        records = [a for s in scenes for a in s["conditions"].get(condition, [])]
        detections = len(records)
        attempts = sum(a["planned"] for a in records)
        successes = sum(a.get("success", False) for a in records)
        hits = sum(a.get("hit", False) for a in records)
        summary[condition] = {
            "detections": detections,
            "attempts": attempts,
            "successes": successes,
            "hits": hits,
            "rho_a": _ratio(attempts, detections),
            "rho_s": _ratio(successes, detections),
            "rho_s_over_rho_a": _ratio(successes, attempts),
            "rho_h": _ratio(hits, attempts),
        }
    return summary


def _ratio(a: int, b: int) -> float | None:
    return round(a / b, 6) if b else None


def evaluate_folder(
    src: str | Path,
    out: str | Path,
    config: EvaluateConfig = EvaluateConfig(),
    *,
    overwrite: bool = False,
    on_outcome: Callable[[Outcome], None] | None = None,
) -> list[Outcome]:
    """Evaluate every ``src/<scene>/truth.json``: ``out/<scene>.json`` per scene and
    ``out/summary.json`` (:func:`summarise_attempts` per condition, over this run's scenes). The
    completed condition completes the partials with ``config.completion_method``, or reads
    ``config.completed`` when given."""
    src = Path(src)
    truths = sorted(src.glob(f"*/{TRUTH_FILE}"))
    if not truths:
        raise InputError(f"no <scene>/{TRUTH_FILE} in the folder", src)
    completed = Path(config.completed) if config.completed else None
    if completed is not None and not completed.is_dir():
        raise InputError("completed-clouds folder not found", completed)
    # The weights load once, before any scene.
    completer = make_completer(CompleteConfig(config.completion_method)) if completed is None else None
    settings = to_dict(config) | {"conditions": list(CONDITIONS)}
    sources = (src,) if completed is None else (src, completed)
    output = OutputFolder(out, "plan-evaluate", settings, overwrite, inputs=sources, summaries=(SUMMARY,))

    def process(sample: Sample) -> list[str]:
        result = evaluate_scene(read_truth(sample.inputs[0]), config, CONDITIONS, completed, completer)
        write_json(output.root / f"{sample.id}.json", result)
        return [f"{sample.id}.json"]

    samples = [Sample(t.parent.name, (t,) + _completed_files(completed, t.parent.name)) for t in truths]
    outcomes = run_batch(samples, process, output, on_outcome)
    done = [read_json(output.root / f"{o.sample}.json") for o in outcomes if o.status != "failed"]
    write_json(
        output.root / SUMMARY,
        {"conditions": summarise_attempts(done, CONDITIONS), "scenes": len(done), "per_scene": done},
    )
    return outcomes


def _completed_files(completed: Path | None, scene: str) -> tuple[Path, ...]:
    return () if completed is None else tuple(sorted((completed / scene).glob("*.ply")))
