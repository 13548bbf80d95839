"""Inverse kinematics of the Z1's TCP: damped least squares on the SE(3) error, from a seed and
then from random restarts within the joint limits, under a time limit."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from stbtools.plan.robot import Z1


@dataclass(frozen=True)
class IkResult:
    """``q`` (6,) radians or None; ``position_error_m`` and ``rotation_error_rad`` of the best try;
    ``tries`` the starts used; ``reason`` why there is no ``q``."""

    q: np.ndarray | None
    position_error_m: float
    rotation_error_rad: float
    tries: int
    reason: str = ""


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
    time_limit_s: float = 0.05,
    accept: Callable[[np.ndarray], bool] = lambda q: True,
) -> IkResult:
    """Joint values putting the TCP at ``target`` (4, 4, base frame), within the joint limits.

    Tries ``seed_q`` first, then up to ``restarts`` uniform random starts, until a converged
    solution passes ``accept`` (e.g. a collision check) or ``time_limit_s`` runs out. Each
    iteration steps dq = J^T (J J^T + l^2 I)^-1 e, with e the TCP-frame log of the pose
    error and l = damping * min(1, 10 |e|), and clips to the limits.
    """
    pin = robot.pin
    goal = pin.SE3(target[:3, :3].copy(), target[:3, 3].copy())
    deadline = time.perf_counter() + time_limit_s
    best = (np.inf, np.inf)
    rejected = 0
    for attempt in range(restarts + 1):
        q = (
            np.clip(np.asarray(seed_q, np.float64), robot.lower, robot.upper)
            if attempt == 0
            else rng.uniform(robot.lower, robot.upper)
        )
        for _ in range(iterations):
            pose = robot.tcp_pose(q)
            error = pin.log6(pin.SE3(pose[:3, :3], pose[:3, 3]).actInv(goal)).vector
            position_error = float(np.linalg.norm(pose[:3, 3] - target[:3, 3]))
            rotation_error = float(np.linalg.norm(error[3:]))  # the rotation angle itself
            if position_error < position_tol_m and rotation_error < rotation_tol_rad:
                break
            jacobian = robot.tcp_jacobian(q)
            # Damping fades near the goal, so the last steps converge as fast as Gauss-Newton.
            lam = damping * min(1.0, float(np.linalg.norm(error)) * 10)
            step = jacobian.T @ np.linalg.solve(jacobian @ jacobian.T + lam**2 * np.eye(6), error)
            q = np.clip(q + step, robot.lower, robot.upper)
        if position_error < best[0]:
            best = (position_error, rotation_error)
        if position_error < position_tol_m and rotation_error < rotation_tol_rad:
            if accept(q):
                return IkResult(q, position_error, rotation_error, attempt + 1)
            rejected += 1
        if time.perf_counter() > deadline:
            break
    reason = (
        f"{rejected} solutions found, every one in collision"
        if rejected
        else f"no joint values within the limits reach the pose (closest {best[0] * 1000:.1f} mm, "
        f"{np.degrees(best[1]):.1f} deg)"
    )
    return IkResult(None, best[0], best[1], attempt + 1, reason)
