"""The plan stage: target, occupancy map, grasp, IK and a collision-free Z1 trajectory for one scene.

Steps (each timed): pick the ripe berry nearest the TCP (:mod:`target`; where the clouds carry
sigma, the surest of the nearly nearest) and estimate its centre; grow each cloud that carries
sigma by ``sigma_k`` sigma about its centroid;
voxelise every berry and the rest of the scene (leaves, stems: its scene cloud) into inflated
occupancy maps (:mod:`occupancy`); rank grasp candidates (:mod:`grasp`); for each in turn solve
collision-free IK for the grasp and a pre-grasp ``approach_m`` behind it (:mod:`ik`,
:mod:`collision`), check the straight approach between them, and plan start -> pre-grasp with
RRT-Connect (:mod:`rrt`), then shortcut it.

The jaws follow one schedule (:func:`jaw_schedule`, recorded in ``plan.json``): open to the grasp
opening at the start pose and held there through the transit, the pre-grasp and the approach, then
closed at the grasp; every check of the search uses that opening.

The target is an obstacle like any other on the way to the pre-grasp (transit); only the straight
approach and the closing jaws use the map without it. Where the plan is given unknown space
(:mod:`stbtools.plan.unknown`), the gripper keeps out of it on the straight approach and while
closing, and the grasp ranking counts it as obstacle points. Every plan also keeps out of the supports:
the arm's own base plane and what the scene adds (the ground). When no plan keeps clear of the
scene cloud, and ``push_scene`` is set, the search runs again with the scene cloud left out of the
map (leaves and stems may be pushed aside; berries never). The tiers go from the safe margin
(``safe_margin_m``, ``voxel_size_m`` voxels) to the tight one (``margin_m``, the finer
``tight_voxel_size_m`` voxels, since no margin covers what a coarse voxel adds to a surface).

Searches are bounded by budgets (IK restarts, RRT samples) and seeded per call: the same scene and
config give the same trajectory in any process. ``ik_time_s`` and ``path_time_s`` add wall-clock
limits for live use (0 turns them off). When no plan exists, the result says why, and ``cause``
names the furthest step any grasp candidate reached: ``unreachable`` (no candidate pose within
the arm's reach), ``no_ik`` (reachable, but every IK solution collides), ``no_path`` (a
collision-free grasp, but no collision-free approach or path to it), or ``no_grasp``,
``start_invalid``, ``no_target``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Annotated, Literal

import numpy as np
from scipy.spatial import cKDTree

from stbtools.config import POSITIVE, SIGNED, Range, check_config
from stbtools.io.documents import GraspRecord, JawPhase, OccupancyRecord, PlanDocument, SupportRecord
from stbtools.io.scene import Scene
from stbtools.optional import require
from stbtools.plan.collision import CollisionChecker, Obstacle
from stbtools.plan.grasp import GraspCandidate, grasp_candidates, rank_grasps
from stbtools.plan.ik import solve_batch
from stbtools.plan.occupancy import OccupancyMap, encode_keys, inflate, voxel_keys
from stbtools.plan.robot import DEFAULT_CAMERA_TO_BASE, JOINTS, READY_Q, Z1, Chain, Gripper
from stbtools.plan.rrt import rrt_connect, shortcut
from stbtools.plan.target import select_target
from stbtools.types import Support

# The plane the arm is mounted on: always a support, whatever the scene says.
BASE_PLANE = Support("base plane", (0.0, 0.0, 1.0), 0.0)
# Failure causes in the order a grasp candidate gets through the planner's steps.
SEARCH_CAUSES = ("unreachable", "no_ik", "no_path")
# Largest joint motion between two IK solutions 5 mm apart on a straight approach, radians.
_LINE_JUMP_RAD = 0.25


@dataclass(frozen=True)
class PlanConfig:
    """Parameters of the plan stage."""

    voxel_size_m: Annotated[float, Range(0.001, 0.05)] = 0.002
    """Occupancy voxel edge, metres (2 mm: a finger fits between berries 2 to 12 mm apart where it
    truly fits, which 4 mm voxels and a 5 mm margin close)."""
    margin_m: float = 0.0
    """Safety margin the occupancy map (and every support) is inflated by, metres (0: the voxels
    holding points; the grasps are ranked by their clearance, so the roomiest are tried first)."""
    tight_voxel_size_m: Annotated[float, Range(0.0005, 0.05)] = 0.001
    """Voxel edge of the tiers with margin_m, metres: no margin covers there what a voxel holding a
    point adds to the surface (up to one voxel), so they are finer (1 mm: gaps of 2 mm between
    berries stay open where 2 mm voxels close them)."""
    safe_margin_m: float = 0.003
    """A wider margin tried first (then ``margin_m``): a grasp that keeps this far from every
    obstacle is preferred to a tighter one, as the clouds are not the truth, metres."""
    include_scene_cloud: bool = True
    """Also make the scene's other points (its scene_cloud, if any: leaves, stems) obstacles."""
    push_scene: bool = True
    """When no plan keeps clear of the scene cloud, plan again with it left out of the map
    (leaves and stems may be pushed aside; berries never), but for its points attached to a berry."""
    attached_m: float = 0.008
    """Scene points this close to another berry's cloud are part of that berry (its calyx) and stay
    obstacles when the scene cloud is pushed, metres."""
    workspace_m: Annotated[float, Range(0.8, 10)] = 1.5
    """Obstacle points outside the cube of this half-edge about the arm's base are left out of the
    maps (and counted in plan.json's occupancy.far_points), metres: no part of the Z1 (reach 0.745 m)
    gets there. It bounds the maps: at most one voxel per point within it (a stray point kilometres
    away adds none), voxel indices of at most 20000, and dense grids of at most 2^23 voxels."""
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
    centre: Literal["centroid", "cap"] = "centroid"
    """Where the grasp centres on the target: its cloud's centroid (a whole berry: completed or
    true), or cap_depth estimated radii behind the centroid along the view ray (a visible cap)."""
    cap_depth: Annotated[float, Range(0, 3)] = 1.0
    """With centre 'cap': how many estimated berry radii the centre lies behind the visible cap's
    centroid (the radius: half the cap's narrower extent across the view ray, 12.5 to 20 mm)."""
    sigma_k: Annotated[float, Range(0, 10)] = 2.0
    """Each point of a cloud that carries an uncertainty (a learned completion's sigma_mm) is pushed
    away from its berry's centroid by sigma_k * sigma before it enters the maps and the jaw opening
    (2: beyond the calibrated 95 % bound, 1.62 sigma); 0: the points as they are."""
    sure_tolerance_m: Annotated[float, Range(0, 1)] = 0.02
    """With clouds that carry sigma, the ripe berries at most this much farther from the TCP than
    the nearest are as near (0.02: less than the spacing of two neighbours' centres in a truss), and
    the one whose completion is surest (lowest mean sigma) is the target (the authors'
    rank_stddev), metres; 0: the nearest."""
    grasp_tries: Annotated[int, Range(1, 1000)] = 16
    """Best-ranked grasp candidates tried before giving up."""
    orientation_samples: Annotated[int, Range(0, 10_000)] = 512
    """Position-only IK solves from seeded random starts that put the TCP at the target's centre
    (solved at once): each is a grasp the arm reaches, checked with one collision check and tried
    first when free; its approach direction also seeds the IK of the even directions."""
    orientation_retry_samples: Annotated[int, Range(0, 10_000)] = 1536
    """When no tier finds a plan (and neither the target nor the start is the reason), this many
    more reaching configurations are drawn and every tier is searched again with all of them: the
    grasps the first search misses are mostly orientations its samples did not reach, and only the
    attempts that fail pay for more (chosen on 30 scenes of seed 1, docs/plan.md); 0: no second
    search, the planner before it."""
    ik_restarts: Annotated[int, Range(0, 1000)] = 2
    """Random restarts of each IK solve after the seeded start."""
    ik_time_s: float = 0.0
    """Wall-clock limit of each IK solve for live use, seconds; 0: none (the restarts alone bound it,
    so the same inputs give the same plan)."""
    ik_rotation_tol_rad: float = 0.02
    """Orientation error an IK solution may leave, radians (0.02 is about 1 degree, 0.4 mm at the
    finger tips)."""
    path_iterations: Annotated[int, Range(1, 10_000_000)] = 1500
    """Samples of each RRT-Connect search to the pre-grasp (its budget)."""
    path_time_s: float = 0.0
    """Wall-clock limit of each path search for live use, seconds; 0: none (path_iterations alone
    bound it, so the same inputs give the same plan)."""
    resolution: Annotated[float, Range(0, 0.1, open_low=True, open_high=True)] = 0.002
    """Collision-check spacing along motions, as a fraction of the joint space's extent (0.002 is
    0.019 rad)."""
    start_q: Annotated[tuple[float, float, float, float, float, float], SIGNED] = READY_Q
    """Start joint values, radians (default: a ready pose, gripper level and forward)."""
    seed: int = 0
    """Seed of the IK restarts and of the path search (each plan is seeded afresh from it)."""

    def __post_init__(self) -> None:
        check_config(self)

    @property
    def repeatable(self) -> bool:
        """True when no wall-clock limit can end a search: the same inputs give the same plan."""
        return self.ik_time_s == 0 and self.path_time_s == 0


@dataclass(frozen=True, eq=False)
class ObstacleVoxels:
    """The observed voxels (before inflation) the plan's maps were made of, each (k, 3) int64:
    the ``target``'s, the ``berries``' (every other berry) and the ``scene`` cloud's, ``attached``
    the scene voxels next to another berry (its calyx); with the voxel size and margin of the maps
    and the supports kept out of. The transit map is all of them inflated, the approach map all but
    the target; with ``scene_pushed`` both hold only the attached part of the scene cloud."""

    target: np.ndarray
    berries: np.ndarray
    scene: np.ndarray
    attached: np.ndarray
    voxel_size_m: float
    margin_m: float
    supports: tuple[Support, ...]
    scene_pushed: bool = False
    far_points: int = 0
    """Obstacle points left out of the maps, beyond the workspace."""
    _octrees: dict = field(default_factory=dict, repr=False)
    """Each group's coal octree by (group, margin) once built (shared by the copies of other tiers:
    the groups do not change)."""

    def transit(self) -> OccupancyMap:
        """The map on the way to the pre-grasp: every obstacle and the target, inflated."""
        return inflate(_union(self._groups(True)), self.voxel_size_m, self.margin_m)

    def approach(self) -> OccupancyMap:
        """The map of the straight approach and the closing jaws: the same without the target."""
        return inflate(_union(self._groups(False)), self.voxel_size_m, self.margin_m)

    def obstacles(self, with_target: bool) -> list[Obstacle]:
        """The transit (``with_target``) or approach map as collision obstacles: one octree per
        group (the union of the groups inflated is the union of each inflated)."""
        out = []
        for name in self._names(with_target):
            key = (name, self.margin_m)
            if key not in self._octrees:
                self._octrees[key] = inflate(getattr(self, name), self.voxel_size_m, self.margin_m).octree()
            if self._octrees[key] is not None:
                out.append(Obstacle(f"occupancy {name}", self._octrees[key], np.eye(4)))
        return out

    def approach_points(self) -> np.ndarray:
        """(k, 3) obstacle points of the approach map (:func:`thinned`): the same geometry as the
        clouds, few enough to rank grasps by."""
        return thinned((np.concatenate(self._groups(False)) + 0.5) * self.voxel_size_m)

    def arrays(self) -> dict[str, np.ndarray]:
        """The groups' voxels as arrays by name (as an evaluation's ``obstacles.npz`` holds them),
        with the voxel edge and margin."""
        groups = {name: getattr(self, name) for name in ("target", "berries", "scene", "attached")}
        return groups | {"voxel_size_m": np.asarray(self.voxel_size_m, np.float64),
                         "margin_m": np.asarray(self.margin_m, np.float64)}  # fmt: skip

    def _names(self, with_target: bool) -> list[str]:
        # The scene cloud is its attached part (calyces) and the rest (leaves, stems), pushed or not.
        return ["berries", "attached"] + ([] if self.scene_pushed else ["loose"]) + (["target"] if with_target else [])

    def _groups(self, with_target: bool) -> list[np.ndarray]:
        return [getattr(self, name) for name in self._names(with_target)]

    @property
    def loose(self) -> np.ndarray:
        """The scene voxels not attached to a berry (leaves and stems: what pushing leaves out)."""
        return _difference(self.scene, self.attached)


def thinned(points: np.ndarray, spacing_m: float = 0.005) -> np.ndarray:
    """(k, 3) the centres of the ``spacing_m`` cubes (metres) the (n, 3) ``points`` fall in."""
    return (voxel_keys(points, spacing_m) + 0.5) * spacing_m


def _union(groups: list[np.ndarray]) -> np.ndarray:
    keys = np.concatenate(groups)
    return keys[np.unique(encode_keys(keys), return_index=True)[1]] if len(keys) else keys


def _difference(keys: np.ndarray, removed: np.ndarray) -> np.ndarray:
    return keys[~np.isin(encode_keys(keys), encode_keys(removed))] if len(removed) else keys


@dataclass(frozen=True, eq=False)
class PlanResult:
    """One scene's plan. ``trajectory`` (k, 6) radians: start ... pre-grasp (row ``pregrasp_index``)
    ... grasp, or None with ``reason`` saying why and ``cause`` its kind (module docstring);
    ``grasp`` the chosen candidate (base frame); ``centre`` (3,) the target centre it aimed at
    (base frame); ``obstacles`` the voxels of its maps; ``timings_s`` per step; ``checks`` and
    ``check_s`` the collision checks made and their time."""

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
    cause: str = ""
    centre: np.ndarray | None = None
    obstacles: ObstacleVoxels | None = None

    def document(self, robot: Z1) -> PlanDocument:
        """The record written as ``plan.json`` (poses as 4x4 row-major lists)."""
        base_to_camera = np.linalg.inv(robot.camera_to_base)
        grasp = None
        if self.grasp is not None:
            grasp = GraspRecord(
                pose_base=_rounded(self.grasp.pose),
                pose_camera=_rounded(base_to_camera @ self.grasp.pose),
                opening_m=round(self.grasp.opening_m, 6),
                berry_width_m=round(self.grasp.width_m, 6),
                clearance_m=round(min(self.grasp.clearance_m, 1.0), 6),
            )
        return PlanDocument(
            status="planned" if self.trajectory is not None else "no_plan",
            reason=self.reason,
            cause=self.cause,
            target_id=self.target_id,
            collision_checks=self.checks,
            grasp_candidates_tried=self.candidates_tried,
            occupancy=OccupancyRecord(
                len(self.occupancy.voxels),
                self.occupancy.observed,
                self.occupancy.voxel_size_m,
                self.occupancy.margin_m,
                0 if self.obstacles is None else self.obstacles.far_points,
            ),
            camera_to_base=_rounded(robot.camera_to_base, 12),
            opening_max_m=robot.gripper.opening_m,
            finger_length_m=robot.gripper.finger_length_m,
            joints=list(JOINTS),
            supports=None
            if self.obstacles is None
            else [SupportRecord(s.name, list(s.normal), s.offset) for s in self.obstacles.supports],
            scene_cloud_pushed=None if self.obstacles is None else self.obstacles.scene_pushed,
            target_centre_base=None if self.centre is None else _rounded(self.centre),
            grasp=grasp,
            trajectory_rad=None if self.trajectory is None else _rounded(self.trajectory, 12),
            pregrasp_index=None if self.trajectory is None else self.pregrasp_index,
            jaws=None
            if self.trajectory is None or grasp is None
            else jaw_schedule(len(self.trajectory), self.pregrasp_index, grasp.opening_m, grasp.berry_width_m),
        )


def jaw_schedule(rows: int, pregrasp_index: int, opening_m: float, held_m: float) -> list[JawPhase]:
    """The jaw opening along a trajectory of ``rows`` rows, the one schedule the planner plans with
    and the judge checks: the jaws open to the grasp's ``opening_m`` at the start pose, before the
    arm moves, and hold it through the transit (start to pre-grasp), at the pre-grasp and along the
    straight approach; at the grasp (the last row) they close towards ``held_m``, the berry's width
    between them (they stop where they meet it). Why a Z1 would do so: docs/plan.md."""
    last = rows - 1
    return [
        JawPhase("transit", 0, pregrasp_index, opening_m, opening_m),
        JawPhase("pregrasp", pregrasp_index, pregrasp_index, opening_m, opening_m),
        JawPhase("approach", pregrasp_index, last, opening_m, opening_m),
        JawPhase("closing", last, last, opening_m, min(held_m, opening_m)),
    ]


def make_robot(scene: Scene, config: PlanConfig) -> Z1:
    """The Z1 of a scene: its camera-to-base transform (the default mount when it gives none) and the
    configured gripper."""
    mount = DEFAULT_CAMERA_TO_BASE if scene.camera_to_base is None else scene.camera_to_base
    return Z1(Gripper(opening_m=config.max_opening_m, finger_length_m=config.finger_length_m), mount)


def sigma_inflated(points: np.ndarray, sigma_mm: np.ndarray | None, k: float) -> np.ndarray:
    """(n, 3) points pushed radially away from their centroid by ``k`` times each point's (n,)
    ``sigma_mm`` (millimetres; the points in metres): the cloud grown to a bound of its
    uncertainty. The points themselves when there is no sigma or ``k`` is 0."""
    if sigma_mm is None or k == 0:
        return points
    offset = points - points.mean(axis=0)
    length = np.linalg.norm(offset, axis=1, keepdims=True)
    unit = np.divide(offset, length, out=np.zeros_like(offset), where=length > 0)
    return points + unit * (k * np.asarray(sigma_mm, np.float64)[:, None] / 1000)


def choose_target(scene: Scene, config: PlanConfig, robot: Z1, candidates: set[int] | None = None) -> int | None:
    """Index in ``scene.berries`` of the target: the ripe berry nearest the TCP at the start pose
    or, where the clouds carry sigma, the surest of those within ``config.sure_tolerance_m`` of the
    nearest (:func:`~stbtools.plan.target.select_target`); ``candidates`` (ids) limits the choice."""
    if not scene.berries:
        return None
    centroids = np.array([robot.to_base(b.points).mean(axis=0) for b in scene.berries])
    # A berry seen but not measured, or one outside the candidates, is an obstacle, never a target.
    labels = [b.label if b.detected and (candidates is None or b.id in candidates) else "unripe" for b in scene.berries]
    sigma = [None if b.sigma_mm is None else float(np.mean(b.sigma_mm)) for b in scene.berries]
    ee = robot.tcp_pose(np.asarray(config.start_q, np.float64))[:3, 3]
    if all(s is None for s in sigma):
        return select_target(labels, centroids, ee)
    return select_target(labels, centroids, ee, sigma, config.sure_tolerance_m)


def estimate_centre(cloud: np.ndarray, camera: np.ndarray, config: PlanConfig) -> np.ndarray:
    """(3,) the target's centre from its (n, 3) cloud (base frame) as ``config.centre`` says: the
    centroid, or ``cap_depth`` radii behind it along the view ray from ``camera`` (3,)."""
    centroid = cloud.mean(axis=0)
    if config.centre == "centroid":
        return centroid
    view = centroid - camera
    view /= np.linalg.norm(view)
    across = (cloud - centroid) - np.outer((cloud - centroid) @ view, view)
    axes = np.linalg.eigh(across.T @ across)[1][:, 1:]  # the two directions across the view ray
    extents = np.ptp(np.percentile(across @ axes, [2, 98], axis=0), axis=0)
    radius = float(np.clip(extents.min() / 2, 0.0125, 0.02))
    return centroid + config.cap_depth * radius * view


def plan_scene(
    scene: Scene,
    config: PlanConfig = PlanConfig(),
    robot: Z1 | None = None,
    target_id: int | None = None,
    supports: tuple[Support, ...] = (BASE_PLANE,),
    centre: np.ndarray | None = None,
    unknown: OccupancyMap | None = None,
) -> PlanResult:
    """Plan a grasp of the scene's nearest ripe berry (or of berry ``target_id``), keeping out of
    ``supports`` (base-frame half-spaces; the arm's base plane is always one) and, with the
    gripper on its straight approach and while closing, of ``unknown``, space no camera saw
    (:mod:`stbtools.plan.unknown`; None: unknown space is free), which the grasp ranking counts
    as obstacle points too; see the module docstring for the steps. ``robot`` defaults to
    :func:`make_robot` of the scene; ``centre`` (3,), base frame, is the target's centre where it
    is known (the truth's, for the oracle), else it is estimated from the target's cloud."""
    robot = robot or make_robot(scene, config)
    supports = (BASE_PLANE, *(s for s in supports if s != BASE_PLANE))
    timings: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(step: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[step] = timings.get(step, 0.0) + now - clock
        clock = now

    start_q = np.asarray(config.start_q, np.float64)
    clouds = [robot.to_base(sigma_inflated(b.points, b.sigma_mm, config.sigma_k)) for b in scene.berries]
    if target_id is None:
        chosen = choose_target(scene, config, robot)
    else:
        chosen = next(k for k, b in enumerate(scene.berries) if b.id == target_id)
    lap("target")
    rest = robot.to_base(scene.rest) if config.include_scene_cloud and len(scene.rest) else np.empty((0, 3))
    voxels = _voxelised(clouds, chosen, rest, config.voxel_size_m, config, supports)
    fences = [
        Obstacle(f"support {s.name}", require("coal", "plan").Halfspace(np.array(s.normal), s.offset + config.margin_m),
                 np.eye(4), support=True)
        for s in supports
    ]  # fmt: skip
    # Unknown space is kept out of where the gripper closes and on its straight approach (the
    # approach map's checks): the gripper's boxes alone, as the arm behind them moves in seen space.
    unseen = None if unknown is None else unknown.octree()
    unseen_fence = [] if unseen is None else [Obstacle("unknown space", unseen, np.eye(4), gripper_only=True)]
    # The ranking counts unknown space as obstacle points too, one per 5 mm cube as the map's own:
    # a grasp whose corridor and closing volume were seen free ranks above one reaching into it.
    unseen_points = np.empty((0, 3)) if unknown is None else thinned(unknown.centres())
    checks = [0, 0.0]
    lap("occupancy")

    def result(reason: str, cause: str, target_id=None, grasp=None, trajectory=None, pregrasp=0, tried=0,
               centre=None, used=voxels) -> PlanResult:  # fmt: skip
        timings["total"] = sum(timings.values())
        return PlanResult(target_id, chosen, grasp, trajectory, pregrasp, reason, used.transit(), dict(timings),
                          int(checks[0]), float(checks[1]), tried, cause, centre, used)  # fmt: skip

    if chosen is None:
        return result("no ripe berry in the scene", "no_target")
    target_id = scene.berries[chosen].id
    if not robot.within_limits(start_q):
        return result("the start configuration is outside the joint limits", "start_invalid", target_id)
    camera = robot.camera_to_base[:3, 3]
    # The centre comes from the cloud as seen or completed: sigma grows a cloud, it does not move it.
    if centre is None:
        centre = estimate_centre(robot.to_base(scene.berries[chosen].points), camera, config)
    # Safest first: with the wider margin, then the scene cloud pushed; then both again with the margin.
    pushes = [False] + ([True] if config.push_scene and len(voxels.scene) else [])
    margins = sorted({config.safe_margin_m, config.margin_m}, reverse=True)
    fine: list[ObstacleVoxels] = []  # the tight tiers' finer voxels, made when a tight tier is reached
    failures: list[tuple[int, str]] = []
    tried = 0
    rng = np.random.default_rng([config.seed, target_id & 0x7FFFFFFF])
    solved: dict[bytes, np.ndarray] = {}  # each grasp pose's IK solutions, solved once for every tier
    reached: list[tuple[np.ndarray, np.ndarray]] = []
    for search, samples in enumerate((config.orientation_samples, config.orientation_retry_samples)):
        if search and (not samples or min(rank for rank, _ in failures) < 0):
            break  # no second search, or the target or the start is the problem: more samples do not help
        reached += [(robot.tcp_pose(q)[:3, :3].copy(), q)
                    for q in _reaching(robot.chain, centre, start_q if not search else None, rng, samples)]  # fmt: skip
        candidates = grasp_candidates(clouds[chosen], camera, config.max_opening_m, config.jaw_clearance_m,
                                      config.max_approach_deg, centre=centre, reached=reached)  # fmt: skip
        ranked: dict[bool, tuple[list[GraspCandidate], list[GraspCandidate]]] = {}  # by scene_pushed
        lap("grasp")  # the reaching configurations and the candidates
        for margin, pushed in ((m, p) for m in margins for p in pushes):
            base = voxels
            if margin == config.margin_m and config.tight_voxel_size_m != config.voxel_size_m:
                if not fine:
                    fine.append(_voxelised(clouds, chosen, rest, config.tight_voxel_size_m, config, supports))
                base = fine[0]
            used = replace(base, margin_m=margin, scene_pushed=pushed)
            transit = CollisionChecker(robot, used.obstacles(True) + fences)
            approach = CollisionChecker(robot, used.obstacles(False) + fences + unseen_fence)
            lap("occupancy")
            found = _plan_tier(robot, config, transit, approach, used, start_q, candidates, reached, rng, lap,
                               target_id, solved, ranked, unseen_points)  # fmt: skip
            for checker in (transit, approach):
                checks[0] += checker.checks
                checks[1] += checker.seconds
            tried += found.tried
            if found.trajectory is not None:
                return result("", "", target_id, found.grasp, found.trajectory, found.pregrasp, tried, centre, used)
            failures.append((found.rank, found.reason))
            if found.rank == -1:  # the target itself is the problem: no tier helps
                break
    rank, reason = max(failures, key=lambda f: f[0])
    cause = {-2: "start_invalid", -1: "no_grasp"}.get(rank) or SEARCH_CAUSES[rank]
    return result(reason, cause, target_id, tried=tried, centre=centre)


def _voxelised(
    clouds: list[np.ndarray],
    chosen: int | None,
    rest: np.ndarray,
    size: float,
    config: PlanConfig,
    supports: tuple[Support, ...],
) -> ObstacleVoxels:
    """The observed voxels of every group (module docstring) at voxel edge ``size`` (metres):
    the berries' (n_i, 3) ``clouds`` and the scene cloud ``rest`` (m, 3), base frame, but for
    their points beyond ``config.workspace_m``."""
    within = [c[np.abs(c).max(axis=1, initial=0) <= config.workspace_m] for c in [*clouds, rest]]
    far = sum(map(len, [*clouds, rest])) - sum(map(len, within))
    clouds, rest = within[:-1], within[-1]
    others = [c for k, c in enumerate(clouds) if k != chosen]
    berry_keys = voxel_keys(np.concatenate(others) if others else np.empty((0, 3)), size)
    scene_keys = voxel_keys(rest, size)
    attached = (
        cKDTree(berry_keys).query(scene_keys, distance_upper_bound=config.attached_m / size + 1)[0]
        <= config.attached_m / size
        if len(berry_keys) and len(scene_keys)
        else np.zeros(len(scene_keys), bool)
    )
    target = voxel_keys(clouds[chosen], size) if chosen is not None else np.empty((0, 3), np.int64)
    return ObstacleVoxels(
        target, berry_keys, scene_keys, scene_keys[attached], size, config.margin_m, supports, far_points=far
    )


@dataclass(frozen=True, eq=False)
class _Found:
    """What one search tier found: a trajectory, or the furthest step reached (``rank``: an index
    of SEARCH_CAUSES, -1 no grasp candidate, -2 an invalid start) and why."""

    rank: int
    reason: str
    tried: int
    grasp: GraspCandidate | None = None
    trajectory: np.ndarray | None = None
    pregrasp: int = 0


def _plan_tier(
    robot: Z1,
    config: PlanConfig,
    transit: CollisionChecker,
    approach: CollisionChecker,
    voxels: ObstacleVoxels,
    start_q: np.ndarray,
    candidates: list[GraspCandidate],
    reached: list[tuple[np.ndarray, np.ndarray]],
    rng: np.random.Generator,
    lap,
    target_id: int,
    solved: dict[bytes, np.ndarray],
    ranked: dict[bool, tuple[list[GraspCandidate], list[GraspCandidate]]],
    unseen_points: np.ndarray,
) -> _Found:
    """Grasp candidates, IK, closing, approach and path with one pair of maps (transit, approach);
    ``solved`` holds the IK solutions of the grasp poses solved by earlier tiers, and gains this one's;
    ``ranked`` the candidates ranked (reaching configurations' own grasps, the others) by whether
    the scene cloud is pushed: the ranking's obstacle points, one per 5 mm cube, and the (u, 3)
    ``unseen_points`` of unknown space do not depend on the margin, and the first tier of each
    push setting ranks for the finer tiers too."""
    transit.set_opening(config.max_opening_m)
    hits = transit.collisions(start_q)
    if hits:
        return _Found(-2, f"the start configuration is in collision ({'; '.join(hits)})", 0)
    if not candidates:
        return _Found(
            -1, f"berry {target_id} is wider than the gripper opens ({config.max_opening_m * 1000:.0f} mm)", 0
        )
    key = voxels.scene_pushed
    if key not in ranked:
        points = np.concatenate([voxels.approach_points(), unseen_points])
        ranked[key] = (
            rank_grasps([g for g in candidates if g.exact], points, robot.gripper, config.approach_m),
            rank_grasps([g for g in candidates if not g.exact], points, robot.gripper, config.approach_m),
        )
    exact, others = ranked[key]
    # A reaching configuration's own grasp is solved already: one check says whether it is free, and
    # the free ones go first, best ranked first (a search like the reachability one, within the
    # samples); checked in rank order until enough are free.
    free: list[GraspCandidate] = []
    for grasp in exact:
        if len(free) == config.grasp_tries:
            break
        approach.set_opening(grasp.opening_m)
        if approach.is_valid(np.asarray(grasp.seed_q)):
            free.append(grasp)
    candidates = (free + others)[: config.grasp_tries]
    lap("grasp")
    solutions = _grasp_solutions(robot.chain, candidates, reached, start_q, rng, config, solved)
    step = step_rad(robot, config)
    best, reasons = 0, []
    tried = 0
    for tried, (grasp, found) in enumerate(zip(candidates, solutions), start=1):
        for checker in (transit, approach):
            checker.set_opening(grasp.opening_m)
        valid = next((q for q in found if approach.is_valid(q)), None)
        if valid is None or not approach.closes_clear(valid, grasp.opening_m, grasp.width_m):
            lap("ik")
            best = max(best, 1 if len(found) else 0)
            reasons.append(
                "grasp pose: no joint values within the limits reach the pose"
                if not len(found)
                else f"grasp pose: {len(found)} solutions found, every one in collision"
                if valid is None
                else "the closing jaws squeeze an obstacle"
            )
            continue
        line = _approach_line(robot, approach, grasp, valid, config, step)
        lap("ik")
        best = max(best, 2)
        if line is None:
            reasons.append("the straight approach is blocked or leaves the joint limits")
            continue
        if not transit.is_valid(line[0]):
            reasons.append("the pre-grasp is in collision with the target's map")
            continue
        if not transit.is_valid(start_q):  # the jaws open at the start pose (jaw_schedule)
            reasons.append("the start pose is in collision with the jaws open to this grasp")
            continue
        path = joint_path(robot, transit, start_q, line[0], rng, config, step)
        lap("path")
        if path is None:
            reasons.append(f"no collision-free path to the pre-grasp within {config.path_iterations} samples")
            continue
        return _Found(2, "", tried, grasp, np.concatenate([path, line[1:]]), len(path) - 1)
    return _Found(best, f"berry {target_id}: no grasp of {tried} tried can be reached: {_most_common(reasons)}", tried)


def _grasp_solutions(
    chain: Chain,
    candidates: list[GraspCandidate],
    reached: list[tuple[np.ndarray, np.ndarray]],
    start_q: np.ndarray,
    rng: np.random.Generator,
    config: PlanConfig,
    solved: dict[bytes, np.ndarray],
) -> list[np.ndarray]:
    """Per candidate, the (k, 6) IK solutions of its grasp pose, in the order of their starts: a
    reaching configuration's own grasp its joint values alone; any other from the joint values of
    its approach's reaching configuration (or of the one whose approach is nearest, else the start
    pose), then ``config.ik_restarts`` random starts, every candidate not in ``solved`` (by pose)
    solved at once and added to it."""
    directions = np.array([r[:, 0] for r, _ in reached]).reshape(-1, 3)
    solve = [k for k, grasp in enumerate(candidates) if not grasp.exact and grasp.pose.tobytes() not in solved]
    starts = []
    for k in solve:
        grasp = candidates[k]
        if grasp.seed_q is not None:
            seed = grasp.seed_q
        elif len(reached):
            seed = reached[int(np.argmax(directions @ grasp.pose[:3, 0]))][1]
        else:
            seed = start_q
        starts.append([seed, *rng.uniform(chain.lower, chain.upper, (config.ik_restarts, 6))])
    if solve:
        goals = np.repeat(np.array([candidates[k].pose for k in solve]), config.ik_restarts + 1, axis=0)
        q, converged = solve_batch(chain, np.array(starts).reshape(-1, 6), goals[:, :3, 3], goals[:, :3, :3],
                                   rotation_tol_rad=config.ik_rotation_tol_rad)  # fmt: skip
        q, converged = q.reshape(len(solve), -1, 6), converged.reshape(len(solve), -1)
        for row, k in enumerate(solve):
            solved[candidates[k].pose.tobytes()] = q[row][converged[row]]
    return [np.asarray(g.seed_q)[None] if g.exact else solved[g.pose.tobytes()] for g in candidates]


def _approach_line(
    robot: Z1, checker: CollisionChecker, grasp: GraspCandidate, q: np.ndarray, config: PlanConfig, step: float
) -> np.ndarray | None:
    """(k, 6) joint values along the straight approach to ``grasp`` (at joint values ``q``),
    pre-grasp first and grasp last, every ``approach_step_m`` solved from ``q`` at once; None unless
    each converges, stays near its neighbour, and it and the motion to it are valid for ``checker``."""
    steps = max(int(np.ceil(config.approach_m / config.approach_step_m)), 1)
    back = config.approach_m * np.arange(1, steps + 1) / steps
    positions = grasp.pose[:3, 3] - back[:, None] * grasp.pose[:3, 0]
    rotations = np.broadcast_to(grasp.pose[:3, :3], (steps, 3, 3))
    line, converged = solve_batch(
        robot.chain, np.tile(q, (steps, 1)), positions, rotations, rotation_tol_rad=config.ik_rotation_tol_rad
    )
    if not converged.all():
        return None
    path = np.concatenate([q[None], line])
    # A step of the TCP this short moves no joint far: a jump is another IK branch, not this line.
    if np.abs(np.diff(path, axis=0)).max() > _LINE_JUMP_RAD:
        return None
    for a, b in zip(path[:-1], path[1:]):
        if not (checker.is_valid(b) and checker.motion_valid(a, b, step)):
            return None
    return path[::-1].copy()


def _reaching(
    chain: Chain, point: np.ndarray, start_q: np.ndarray | None, rng: np.random.Generator, count: int
) -> np.ndarray:
    """(k, 6) joint values putting the TCP at ``point`` (orientation free), from ``start_q`` (if
    given) and random starts, ``count`` in all, solved at once; the starts that do not converge give none."""
    if not count:
        return np.empty((0, 6))
    given = np.empty((0, 6)) if start_q is None else start_q[None]
    starts = np.concatenate([given, rng.uniform(chain.lower, chain.upper, (count - len(given), 6))])
    q, converged = solve_batch(chain, starts, np.tile(point, (count, 1)), iterations=40)
    return q[converged]


def step_rad(robot: Z1, config: PlanConfig) -> float:
    return config.resolution * float(np.linalg.norm(robot.upper - robot.lower))


def joint_path(
    robot: Z1,
    checker: CollisionChecker,
    start: np.ndarray,
    goal: np.ndarray,
    rng: np.random.Generator,
    config: PlanConfig,
    step: float,
) -> np.ndarray | None:
    """(m, 6) collision-free joint path start -> goal: the direct motion when it is free, else
    RRT-Connect's path, shortcut; None when the budget finds none."""

    def motion(a: np.ndarray, b: np.ndarray) -> bool:
        return checker.motion_valid(a, b, step)

    if motion(start, goal):
        return np.stack([start, goal])
    path = rrt_connect(start, goal, robot.lower, robot.upper, checker.is_valid, motion, rng,
                       config.path_iterations, time_limit_s=config.path_time_s)  # fmt: skip
    return None if path is None else shortcut(path, motion)


def _most_common(reasons: list[str]) -> str:
    return max(sorted(set(reasons)), key=reasons.count)


def _rounded(array: np.ndarray, decimals: int = 6) -> list:
    return np.round(np.asarray(array, np.float64), decimals).tolist()
