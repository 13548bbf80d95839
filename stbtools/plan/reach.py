"""Is a berry reachable at all? A search over the arm's grasps of the true geometry, with a long
budget, independent of what any planner knows or chooses.

A berry is **reachable** when some grasp of it exists that the world allows: the TCP at its true
centre, in any orientation the arm can take there whose jaws, open to the true berry's extent
across them plus the jaw clearance, fit the gripper's opening, such that

- the grasp and the straight approach to it (``approach_m`` back along the approach direction)
  have collision-free IK against the true bodies that may not be pushed (every other berry with
  its calyx, the background, the supports; leaves and stems may be pushed, so they do not block),
  with the arm clear of itself;
- closing the jaws squeezes no other berry;
- a collision-free path from the start pose to the pre-grasp exists with the target an obstacle
  too (RRT-Connect with ``reach_path_iterations`` samples).

The grasps searched are the arm configurations that put the TCP at the centre: position-only IK
from ``reach_samples`` seeded random starts (the orientation left free), so every orientation the
arm can reach there is sampled, not a grid of directions. The search stops at the first grasp that
passes every test: a reachable berry is found fast, an unreachable one costs the whole budget.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Annotated

import numpy as np

from stbtools.config import Range, check_config
from stbtools.plan.collision import CollisionChecker, Obstacle
from stbtools.plan.grasp import GraspCandidate
from stbtools.plan.planner import PlanConfig, joint_path, position_ik, straight_approach
from stbtools.plan.robot import Z1, Gripper
from stbtools.plan.world import BERRY_KINDS, PLANT_KINDS, World

# Farthest the TCP gets from joint2 (the shoulder): upper arm, forearm, wrist and half a finger, metres.
_REACH_M = 0.35 + float(np.hypot(0.218, 0.057)) + 0.07 + 0.0492 + 0.051 + 0.049 + 0.025


@dataclass(frozen=True)
class ReachConfig:
    """The budget of the reachability search (see :mod:`stbtools.plan.reach`)."""

    reach_samples: Annotated[int, Range(1, 1_000_000)] = 400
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
        if not final.is_valid(q):
            stopped.append("the grasp touches another berry, a support or the arm itself")
            continue
        if not _closes_clear(final, q, opening, float(np.ptp(fruit @ pose[:3, 1]))):
            stopped.append("the closing jaws squeeze another berry")
            continue
        line = straight_approach(robot, final, GraspCandidate(pose, opening, 0.0, 0.0, 0.0), q, rng, line_config)
        if isinstance(line, tuple):
            stopped.append("the straight approach is blocked or leaves the joint limits")
            continue
        if not transit.is_valid(line[0]):
            stopped.append("the pre-grasp touches the target")
            continue
        if joint_path(robot, transit, start, line[0], rng, line_config, step) is None:
            stopped.append(f"no path to the pre-grasp within {config.reach_path_iterations} samples")
            continue
        return verdict(True, "", tried, line[-1])
    common = max(sorted(set(stopped)), key=stopped.count)
    return verdict(False, f"{common} ({stopped.count(common)} of {config.reach_samples} grasps)", config.reach_samples)


def _closes_clear(checker: CollisionChecker, q: np.ndarray, opening: float, held: float, step_m: float = 0.001) -> bool:
    """Whether the jaws at ``q`` close from ``opening`` to ``held`` (every ``step_m``) touching
    nothing ``checker`` holds."""
    steps = max(int(np.ceil((opening - held) / step_m)), 1)
    try:
        return all(_valid_at(checker, q, w) for w in np.linspace(opening, min(held, opening), steps + 1)[1:])
    finally:
        checker.set_opening(opening)


def _valid_at(checker: CollisionChecker, q: np.ndarray, opening: float) -> bool:
    checker.set_opening(opening)
    return checker.is_valid(q)
