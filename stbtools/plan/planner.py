"""The plan stage: target, occupancy map, grasp, IK and a collision-free Z1 trajectory for one scene.

Steps (each timed): pick the ripe berry nearest the TCP (:mod:`target`); voxelise every other
berry (ripe or not, and optionally the rest of the scene) into an inflated occupancy map
(:mod:`occupancy`); rank grasp candidates (:mod:`grasp`); for each in turn solve collision-free IK
for the grasp and a pre-grasp ``approach_m`` behind it (:mod:`ik`, :mod:`collision`), check the
straight approach between them, and plan start -> pre-grasp with OMPL's RRTConnect, then shortcut
it. Every search has a time limit. When no plan exists, the result says why.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Annotated

import numpy as np

from stbtools.config import POSITIVE, SIGNED, Range, check_config
from stbtools.io.scene import Scene
from stbtools.optional import require
from stbtools.plan.collision import CollisionChecker, Obstacle
from stbtools.plan.grasp import GraspCandidate, grasp_candidates
from stbtools.plan.ik import solve_ik
from stbtools.plan.occupancy import OccupancyMap, build_occupancy
from stbtools.plan.robot import DEFAULT_CAMERA_TO_BASE, JOINTS, READY_Q, Z1, Gripper
from stbtools.plan.target import select_target


@dataclass(frozen=True)
class PlanConfig:
    """Parameters of the plan stage."""

    voxel_size_m: Annotated[float, Range(0.0025, 0.05)] = 0.004
    """Occupancy voxel edge, metres (2.5 to 5 mm resolves a berry)."""
    margin_m: float = 0.005
    """Safety margin the occupancy map is inflated by, metres."""
    include_scene_cloud: bool = True
    """Also make the scene's other points (its scene_cloud, if any) obstacles."""
    max_opening_m: Annotated[float, POSITIVE] = 0.065
    """Widest jaw opening of the gripper, metres."""
    finger_length_m: float = 0.05
    """Finger length beyond the jaw pivot, metres."""
    jaw_clearance_m: float = 0.005
    """Gap left between each open jaw and the berry, metres."""
    approach_m: float = 0.07
    """Length of the straight approach from the pre-grasp to the grasp, metres."""
    approach_step_m: Annotated[float, POSITIVE] = 0.005
    """TCP step of the approach's IK and collision checks, metres."""
    max_approach_deg: Annotated[float, Range(0, 180)] = 60.0
    """Largest angle between the approach direction and the camera's view ray, degrees."""
    grasp_tries: Annotated[int, Range(1, 1000)] = 8
    """Best-ranked grasp candidates tried before giving up."""
    ik_restarts: Annotated[int, Range(0, 1000)] = 8
    """Random restarts of each IK solve after the seeded start."""
    ik_time_s: Annotated[float, POSITIVE] = 0.05
    """Time limit of each IK solve, seconds."""
    ik_rotation_tol_rad: float = 0.02
    """Orientation error an IK solution may leave, radians (0.02 is about 1 degree, 0.4 mm at the
    finger tips)."""
    path_time_s: Annotated[float, POSITIVE] = 0.5
    """Time limit of each RRTConnect search, seconds."""
    shortcut_time_s: float = 0.02
    """Time limit of the path shortcutting, seconds."""
    resolution: Annotated[float, Range(0, 0.1, open_low=True, open_high=True)] = 0.002
    """Collision-check spacing along motions, as a fraction of the joint space's extent (0.002 is
    0.019 rad)."""
    start_q: Annotated[tuple[float, float, float, float, float, float], SIGNED] = READY_Q
    """Start joint values, radians (default: a ready pose, gripper level and forward)."""
    seed: int = 0
    """Seed of the IK restarts and of OMPL's sampler."""

    def __post_init__(self) -> None:
        check_config(self)


@dataclass(frozen=True, eq=False)
class PlanResult:
    """One scene's plan. ``trajectory`` (k, 6) radians: start ... pre-grasp (row ``pregrasp_index``)
    ... grasp, or None with ``reason`` saying why; ``grasp`` the chosen candidate (base frame);
    ``timings_s`` per step; ``checks`` and ``check_s`` the collision checks made and their time."""

    target_id: int | None
    target_index: int | None
    grasp: GraspCandidate | None
    trajectory: np.ndarray | None
    pregrasp_index: int
    reason: str
    occupancy: OccupancyMap
    timings_s: dict[str, float] = field(default_factory=dict)
    checks: int = 0
    check_s: float = 0.0
    candidates_tried: int = 0

    def to_dict(self, robot: Z1) -> dict:
        """The JSON record written as ``plan.json`` (poses as 4x4 row-major lists)."""
        base_to_camera = np.linalg.inv(robot.camera_to_base)
        doc: dict[str, object] = {
            "status": "planned" if self.trajectory is not None else "no_plan",
            "reason": self.reason,
            "target_id": self.target_id,
            "timings_s": {k: round(v, 6) for k, v in self.timings_s.items()},
            "collision_checks": self.checks,
            "collision_check_s": round(self.check_s, 6),
            "grasp_candidates_tried": self.candidates_tried,
            "occupancy": {
                "voxels": len(self.occupancy.voxels),
                "observed_voxels": self.occupancy.observed,
                "voxel_size_m": self.occupancy.voxel_size_m,
                "margin_m": self.occupancy.margin_m,
            },
            "joints": list(JOINTS),
        }
        if self.grasp is not None:
            doc["grasp"] = {
                "pose_base": _rounded(self.grasp.pose),
                "pose_camera": _rounded(base_to_camera @ self.grasp.pose),
                "opening_m": round(self.grasp.opening_m, 6),
                "berry_width_m": round(self.grasp.width_m, 6),
                "clearance_m": round(min(self.grasp.clearance_m, 1.0), 6),
            }
        if self.trajectory is not None:
            doc["trajectory_rad"] = _rounded(self.trajectory)
            doc["pregrasp_index"] = self.pregrasp_index
        return doc


def make_robot(scene: Scene, config: PlanConfig) -> Z1:
    """The Z1 of a scene: its camera-to-base transform (the default mount when it gives none) and the
    configured gripper."""
    mount = DEFAULT_CAMERA_TO_BASE if scene.camera_to_base is None else scene.camera_to_base
    return Z1(Gripper(opening_m=config.max_opening_m, finger_length_m=config.finger_length_m), mount)


def plan_scene(
    scene: Scene, config: PlanConfig = PlanConfig(), robot: Z1 | None = None, target_id: int | None = None
) -> PlanResult:
    """Plan a grasp of the scene's nearest ripe berry (or of berry ``target_id``); see the module
    docstring for the steps. ``robot`` defaults to :func:`make_robot` of the scene."""
    robot = robot or make_robot(scene, config)
    timings: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(step: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[step] = timings.get(step, 0.0) + now - clock
        clock = now

    start_q = np.asarray(config.start_q, np.float64)
    clouds = [robot.to_base(b.points) for b in scene.berries]
    centroids = np.array([c.mean(axis=0) for c in clouds])
    if target_id is None:
        chosen = select_target([b.label for b in scene.berries], centroids, robot.tcp_pose(start_q)[:3, 3])
    else:
        chosen = next(k for k, b in enumerate(scene.berries) if b.id == target_id)
    lap("target")
    others = [c for k, c in enumerate(clouds) if k != chosen]
    if config.include_scene_cloud and len(scene.rest):
        others.append(robot.to_base(scene.rest))
    occupancy = build_occupancy(
        np.concatenate(others) if others else np.empty((0, 3)), config.voxel_size_m, config.margin_m
    )
    octree = occupancy.octree()
    checker = CollisionChecker(robot, [Obstacle("occupancy", octree, np.eye(4))] if octree is not None else [])
    lap("occupancy")

    def result(reason: str, target_id=None, grasp=None, trajectory=None, pregrasp=0, tried=0) -> PlanResult:
        timings["total"] = sum(timings.values())
        return PlanResult(
            target_id,
            chosen,
            grasp,
            trajectory,
            pregrasp,
            reason,
            occupancy,
            dict(timings),
            checker.checks,
            checker.seconds,
            tried,
        )

    if chosen is None:
        return result("no ripe berry in the scene")
    target_id = scene.berries[chosen].id
    if not robot.within_limits(start_q):
        return result("the start configuration is outside the joint limits", target_id)
    checker.set_opening(config.max_opening_m)
    hits = checker.collisions(start_q)
    if hits:
        return result(f"the start configuration is in collision ({'; '.join(hits)})", target_id)
    camera = robot.camera_to_base[:3, 3]
    # The observed voxels' centres stand for the obstacle points: a tenth as many, same geometry.
    obstacle_points = (
        build_occupancy(np.concatenate(others), config.voxel_size_m, 0.0).centres() if others else np.empty((0, 3))
    )
    candidates = grasp_candidates(
        clouds[chosen],
        obstacle_points,
        camera,
        robot.gripper,
        config.max_opening_m,
        config.jaw_clearance_m,
        config.approach_m,
        config.max_approach_deg,
    )
    lap("grasp")
    if not candidates:
        return result(
            f"berry {target_id} is wider than the gripper opens ({config.max_opening_m * 1000:.0f} mm)", target_id
        )
    rng = np.random.default_rng(config.seed)
    reasons = []
    for tried, grasp in enumerate(candidates[: config.grasp_tries], start=1):
        checker.set_opening(grasp.opening_m)
        approach = _approach(robot, checker, grasp, start_q, rng, config)
        lap("ik")
        if isinstance(approach, str):
            reasons.append(approach)
            continue
        path = _rrt_connect(robot, checker, start_q, approach[0], config)
        lap("path")
        if path is None:
            reasons.append(f"no collision-free path to the pre-grasp within {config.path_time_s} s")
            continue
        trajectory = np.concatenate([path, approach[1:]])
        return result("", target_id, grasp, trajectory, len(path) - 1, tried)
    return result(
        f"berry {target_id}: no grasp of {tried} tried can be reached: {_most_common(reasons)}", target_id, tried=tried
    )


def _approach(
    robot: Z1,
    checker: CollisionChecker,
    grasp: GraspCandidate,
    start_q: np.ndarray,
    rng: np.random.Generator,
    config: PlanConfig,
) -> np.ndarray | str:
    """(k, 6) joint values along the straight approach, pre-grasp first and grasp last, each
    collision-free and the motions between them too; or the reason there is none."""
    step = _step_rad(robot, config)
    grasp_ik = solve_ik(
        robot,
        grasp.pose,
        start_q,
        rng,
        config.ik_restarts,
        time_limit_s=config.ik_time_s,
        rotation_tol_rad=config.ik_rotation_tol_rad,
        accept=checker.is_valid,
    )
    if grasp_ik.q is None:
        return f"grasp pose: {grasp_ik.reason}"
    steps = max(int(np.ceil(config.approach_m / config.approach_step_m)), 1)
    path = [grasp_ik.q]
    for s in range(1, steps + 1):  # backwards from the grasp, so each solve starts next to the last
        pose = grasp.pose.copy()
        pose[:3, 3] -= grasp.pose[:3, 0] * config.approach_m * s / steps
        ik = solve_ik(
            robot,
            pose,
            path[-1],
            rng,
            restarts=0,
            time_limit_s=config.ik_time_s,
            rotation_tol_rad=config.ik_rotation_tol_rad,
            accept=checker.is_valid,
        )
        if ik.q is None or not checker.motion_valid(path[-1], ik.q, step):
            return "the straight approach is blocked or leaves the joint limits"
        path.append(ik.q)
    return np.array(path[::-1])


def _step_rad(robot: Z1, config: PlanConfig) -> float:
    return config.resolution * float(np.linalg.norm(robot.upper - robot.lower))


def _rrt_connect(
    robot: Z1, checker: CollisionChecker, start: np.ndarray, goal: np.ndarray, config: PlanConfig
) -> np.ndarray | None:
    """(m, 6) collision-free joint path start -> goal from OMPL's RRTConnect, shortcut; None when
    none is found within the time limit. A direct, collision-free motion is taken as it is."""
    if checker.motion_valid(start, goal, _step_rad(robot, config)):
        return np.stack([start, goal])
    ob = require("ompl.base", "plan")
    og = require("ompl.geometric", "plan")
    ou = require("ompl.util", "plan")
    ou.setLogLevel(ou.LOG_NONE)
    ou.RNG.setSeed(config.seed)
    space = ob.RealVectorStateSpace(len(JOINTS))
    bounds = ob.RealVectorBounds(len(JOINTS))
    for j in range(len(JOINTS)):
        bounds.setLow(j, float(robot.lower[j]))
        bounds.setHigh(j, float(robot.upper[j]))
    space.setBounds(bounds)
    setup = og.SimpleSetup(space)
    setup.setStateValidityChecker(lambda state: checker.is_valid(np.array([state[j] for j in range(6)])))
    info = setup.getSpaceInformation()
    info.setStateValidityCheckingResolution(config.resolution)
    states = []
    for q in (start, goal):
        state = space.allocState()
        for j in range(6):
            state[j] = float(q[j])
        states.append(state)
    setup.setStartAndGoalStates(states[0], states[1])
    setup.setPlanner(og.RRTConnect(info))
    solved = setup.solve(config.path_time_s)
    if not solved or str(solved) != "Exact solution":
        return None
    if config.shortcut_time_s > 0:
        setup.simplifySolution(config.shortcut_time_s)
    path = setup.getSolutionPath()
    return np.array([[path.getState(i)[j] for j in range(6)] for i in range(path.getStateCount())])


def _most_common(reasons: list[str]) -> str:
    return max(sorted(set(reasons)), key=reasons.count)


def _rounded(array: np.ndarray) -> list:
    return np.round(np.asarray(array, np.float64), 6).tolist()
