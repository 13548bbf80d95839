"""Inverse kinematics of the Z1's TCP: damped least squares on the SE(3) error, from a seed and
then from random restarts within the joint limits, bounded by the restarts (and optionally a time
limit)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from stbtools.plan.robot import Z1

# Iterations over which a start must halve its pose error to go on.
_STALL_ITERATIONS = 10


@dataclass(frozen=True)
class IkResult:
    """``q`` (6,) radians or None; ``position_error_m`` and ``rotation_error_rad`` of the best try;
    ``tries`` the starts used; ``rejected`` the solutions ``accept`` refused (in collision);
    ``reason`` why there is no ``q``."""

    q: np.ndarray | None
    position_error_m: float
    rotation_error_rad: float
    tries: int
    reason: str = ""
    rejected: int = 0


def solve_ik(
    robot: Z1,
    target: np.ndarray,
    seed_q: np.ndarray,
    rng: np.random.Generator,
    restarts: int = 8,
    iterations: int = 60,
    position_tol_m: float = 5e-4,
    rotation_tol_rad: float = 5e-3,
    damping: float = 0.05,
    time_limit_s: float = 0.0,
    accept: Callable[[np.ndarray], bool] = lambda q: True,
) -> IkResult:
    """Joint values putting the TCP at ``target`` (4, 4, base frame), within the joint limits.

    Tries ``seed_q`` first, then up to ``restarts`` uniform random starts, until a converged
    solution passes ``accept`` (e.g. a collision check) or ``time_limit_s`` runs out (0: no time
    limit, so the result depends on the inputs and ``rng`` alone). Each
    iteration steps dq = J^T (J J^T + l^2 I)^-1 e, with e the TCP-frame log of the pose
    error and l = damping * min(1, 10 |e|), and clips to the limits; a start that has not
    halved its error in 10 iterations is given up for the next.
    """
    pin = robot.pin
    model, data, frame = robot.model, robot.data, robot.tcp_frame
    goal = pin.SE3(target[:3, :3].copy(), target[:3, 3].copy())
    goal_position = goal.translation.copy()
    deadline = time.perf_counter() + time_limit_s if time_limit_s > 0 else np.inf
    best = (np.inf, np.inf)
    rejected = 0
    eye = np.eye(6)
    for attempt in range(restarts + 1):
        q = (
            np.clip(np.asarray(seed_q, np.float64), robot.lower, robot.upper)
            if attempt == 0
            else rng.uniform(robot.lower, robot.upper)
        )
        checkpoint = np.inf
        for iteration in range(iterations):
            pin.computeJointJacobians(model, data, q)  # one forward pass for the pose and the Jacobian
            pin.updateFramePlacement(model, data, frame)
            pose = data.oMf[frame]
            error = pin.log6(pose.actInv(goal)).vector
            position_error = float(np.linalg.norm(pose.translation - goal_position))
            rotation_error = float(np.linalg.norm(error[3:]))  # the rotation angle itself
            if position_error < position_tol_m and rotation_error < rotation_tol_rad:
                break
            size = float(np.linalg.norm(error))
            if iteration % _STALL_ITERATIONS == 0:
                # A start that has not halved its error in this many steps is stuck at a limit: the
                # next start costs less than waiting.
                if size > 0.5 * checkpoint:
                    break
                checkpoint = size
            jacobian = pin.getFrameJacobian(model, data, frame, pin.LOCAL)
            # Damping fades near the goal, so the last steps converge as fast as Gauss-Newton.
            lam = damping * min(1.0, size * 10)
            step = jacobian.T @ np.linalg.solve(jacobian @ jacobian.T + lam**2 * eye, error)
            q = np.minimum(np.maximum(q + step, robot.lower), robot.upper)
        if position_error < best[0]:
            best = (position_error, rotation_error)
        if position_error < position_tol_m and rotation_error < rotation_tol_rad:
            if accept(q):
                return IkResult(q, position_error, rotation_error, attempt + 1, rejected=rejected)
            rejected += 1
        if time.perf_counter() > deadline:
            break
    reason = (
        f"{rejected} solutions found, every one in collision"
        if rejected
        else f"no joint values within the limits reach the pose (closest {best[0] * 1000:.1f} mm, "
        f"{np.degrees(best[1]):.1f} deg)"
    )
    return IkResult(None, best[0], best[1], attempt + 1, reason, rejected)
