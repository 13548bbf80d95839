"""Is a berry reachable at all? A search over the arm's grasps of the true geometry, with a long
budget, independent of what any planner knows or chooses.

A berry is **reachable** when some grasp of it exists that the judge (:mod:`stbtools.plan.judge`)
would call a clean success: the TCP at its true centre (the fruit mesh's volume centroid), in any
orientation the arm can take there whose jaws, open to the true berry's extent across them plus the
jaw clearance, fit the gripper's opening, with the jaws as the plans hold them
(:func:`~stbtools.plan.planner.jaw_schedule`: open at that width from the start pose to the
grasp, then closed), such that

- the open grasp and the straight approach to it (``approach_m`` back along the approach
  direction) have collision-free IK against the target and every true body that may not be
  pushed (every other berry with its calyx, the background, the supports; leaves and stems may be
  pushed, so they do not block), with the arm clear of itself;
- closing the jaws squeezes no other berry;
- a collision-free path from the start pose to the pre-grasp exists with the target an obstacle
  too (RRT-Connect with ``reach_path_iterations`` samples).

The grasps searched are the arm configurations that put the TCP at the centre: position-only IK
from ``reach_samples`` seeded random starts (the orientation left free), so every orientation the
arm can reach there is sampled, not a grid of directions. The search stops at the first grasp that
passes every test: a reachable berry is found fast, an unreachable one costs the whole budget. A
search can miss a grasp; the evaluation adds every detection that some condition's plan grasped
cleanly (a witness, judged on the same truth), so no plan disproves the set it reports.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Annotated

import numpy as np

from stbtools.config import Range, check_config
from stbtools.plan.collision import CollisionChecker, Obstacle
from stbtools.plan.grasp import GraspCandidate
from stbtools.plan.ik import solve_ik
from stbtools.plan.planner import PlanConfig, joint_path, step_rad
from stbtools.plan.robot import Z1, Gripper
from stbtools.plan.world import BERRY_KINDS, PLANT_KINDS, World

# Farthest the TCP gets from joint2 (the shoulder): upper arm, forearm, wrist and half a finger, metres.
_REACH_M = 0.35 + float(np.hypot(0.218, 0.057)) + 0.07 + 0.0492 + 0.051 + 0.049 + 0.025


@dataclass(frozen=True)
class ReachConfig:
    """The budget of the reachability search (see :mod:`stbtools.plan.reach`)."""

    reach_samples: Annotated[int, Range(1, 1_000_000)] = 2000
    """Random starts of the position-only IK, each a candidate grasp of the berry's centre."""
    reach_path_iterations: Annotated[int, Range(1, 10_000_000)] = 20000
    """Samples of the path search from the start pose to each pre-grasp."""

    def __post_init__(self) -> None:
        check_config(self)


@dataclass(frozen=True)
class Reach:
    """``reachable``; ``reason`` what stopped the search when not (the most common failure);
    ``tried`` the candidate grasps tested; ``checks`` the collision checks made."""

    reachable: bool
    reason: str
    tried: int
    checks: int
    grasp_q: tuple[float, ...] | None = None
    """The joint values of the grasp found (radians), or None."""


def reachable(
    world: World, target_id: int, plan: PlanConfig = PlanConfig(), config: ReachConfig = ReachConfig()
) -> Reach:
    """Search for a grasp of berry ``target_id`` that the world allows (module docstring); the
    gripper, start pose, approach length, jaw clearance and collision-check spacing are ``plan``'s,
    seeded by ``plan.seed`` and the berry."""
    robot = Z1(Gripper(opening_m=plan.max_opening_m, finger_length_m=plan.finger_length_m), world.camera_to_base)
    solid = [b for b in world.bodies if b.kind not in PLANT_KINDS]
    transit = CollisionChecker(robot, [Obstacle(b.name, b.geometry, b.pose, b.kind == "support") for b in solid])
    final = CollisionChecker(
        robot,
        [
            Obstacle(b.name, b.geometry, b.pose, b.kind == "support")
            for b in solid
            if not (b.kind in BERRY_KINDS and b.berry == target_id)
        ],
    )
    line_config = replace(
        plan, ik_restarts=0, ik_time_s=0.0, path_time_s=0.0, path_iterations=config.reach_path_iterations
    )
    start = np.asarray(plan.start_q, np.float64)
    centre = world.centre_base(target_id)
    fruit = robot.to_base(world.fruit[target_id]) - centre
    shoulder = robot.frame_position(start, "joint2")

    def verdict(ok: bool, reason: str, tried: int, q: np.ndarray | None = None) -> Reach:
        return Reach(ok, reason, tried, transit.checks + final.checks, None if q is None else tuple(map(float, q)))

    transit.set_opening(plan.max_opening_m)
    if not transit.is_valid(start):
        return verdict(False, "the start pose touches the true geometry", 0)
    if np.linalg.norm(centre - shoulder) > _REACH_M:
        return verdict(
            False, f"the berry is {np.linalg.norm(centre - shoulder):.3f} m from the shoulder, beyond reach", 0
        )
    rng = np.random.default_rng([plan.seed, 1, target_id & 0x7FFFFFFF])
    step = plan.resolution * float(np.linalg.norm(robot.upper - robot.lower))
    stopped: list[str] = []
    for tried in range(1, config.reach_samples + 1):
        q = position_ik(robot, centre, start if tried == 1 else rng.uniform(robot.lower, robot.upper))
        if q is None:
            stopped.append("no joint values put the TCP at the centre")
            continue
        pose = robot.tcp_pose(q).copy()
        opening = 2 * (float(np.abs(fruit @ pose[:3, 1]).max()) + plan.jaw_clearance_m)
        if opening > plan.max_opening_m:
            stopped.append("the berry is wider than the jaws open across this grasp")
            continue
        for checker in (transit, final):
            checker.set_opening(opening)
        if not transit.is_valid(q):
            stopped.append("the open grasp touches the target, another berry, a support or the arm itself")
            continue
        if not final.closes_clear(q, opening, float(np.ptp(fruit @ pose[:3, 1]))):
            stopped.append("the closing jaws squeeze another berry")
            continue
        line = straight_approach(robot, transit, GraspCandidate(pose, opening, 0.0, 0.0, 0.0), q, rng, line_config)
        if isinstance(line, tuple):
            stopped.append("the straight approach is blocked or leaves the joint limits")
            continue
        if not transit.is_valid(start):  # the jaws open there, before the arm moves
            stopped.append("the start pose touches the true geometry with the jaws open to this grasp")
            continue
        if joint_path(robot, transit, start, line[0], rng, line_config, step) is None:
            stopped.append(f"no path to the pre-grasp within {config.reach_path_iterations} samples")
            continue
        return verdict(True, "", tried, line[-1])
    common = max(sorted(set(stopped)), key=stopped.count)
    return verdict(False, f"{common} ({stopped.count(common)} of {config.reach_samples} grasps)", config.reach_samples)


def straight_approach(
    robot: Z1,
    checker: CollisionChecker,
    grasp: GraspCandidate,
    start_q: np.ndarray,
    rng: np.random.Generator,
    config: PlanConfig,
) -> np.ndarray | tuple[int, str]:
    """(k, 6) joint values along the straight approach to ``grasp``, pre-grasp first and grasp last,
    each valid for ``checker`` and the motions between them too (IK from ``start_q``, then
    ``config.ik_restarts`` random starts); or (rank, reason) when there is none (rank: the index in
    SEARCH_CAUSES of how far it got)."""
    step = step_rad(robot, config)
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
        return (1 if grasp_ik.rejected else 0), f"grasp pose: {grasp_ik.reason}"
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
            return 2, "the straight approach is blocked or leaves the joint limits"
        path.append(ik.q)
    return np.array(path[::-1])


def position_ik(
    robot: Z1, point: np.ndarray, q: np.ndarray, iterations: int = 40, tol_m: float = 5e-4
) -> np.ndarray | None:
    """Joint values within the limits putting the TCP at ``point`` (3,), its orientation free
    (damped least squares on the position rows from ``q``), or None when they do not converge."""
    pin, model, data, frame = robot.pin, robot.model, robot.data, robot.tcp_frame
    q = np.clip(np.asarray(q, np.float64), robot.lower, robot.upper)
    for _ in range(iterations):
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacement(model, data, frame)
        error = point - data.oMf[frame].translation
        if np.linalg.norm(error) < tol_m:
            return q
        jacobian = pin.getFrameJacobian(model, data, frame, pin.LOCAL_WORLD_ALIGNED)[:3]
        q = np.clip(
            q + jacobian.T @ np.linalg.solve(jacobian @ jacobian.T + 1e-4 * np.eye(3), error), robot.lower, robot.upper
        )
    return None
