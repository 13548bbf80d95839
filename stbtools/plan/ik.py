"""Inverse kinematics of the Z1's TCP: damped least squares on the SE(3) error, from a seed and
then from random restarts within the joint limits, bounded by the restarts (and optionally a time
limit)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from stbtools.plan.robot import Z1, Chain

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


def solve_batch(
    chain: Chain,
    seeds: np.ndarray,
    positions: np.ndarray,
    rotations: np.ndarray | None = None,
    iterations: int = 60,
    position_tol_m: float = 5e-4,
    rotation_tol_rad: float = 5e-3,
    damping: float = 0.05,
) -> tuple[np.ndarray, np.ndarray]:
    """IK of many goals at once with the batched ``chain``: (n, 6) joint values within the limits from (n, 6) ``seeds``
    towards TCP ``positions`` (n, 3) and, unless None, ``rotations`` (n, 3, 3) (base frame),
    and (n,) bool whether each converged. Damped least squares on the world-aligned error, the
    damping fading near the goal, clipped to the limits; a start that has not halved its error
    in 10 iterations is given up (as :func:`solve_ik` does)."""
    q = np.clip(np.asarray(seeds, np.float64), chain.lower, chain.upper)
    rows = 3 if rotations is None else 6
    converged = np.zeros(len(q), bool)
    active = np.ones(len(q), bool)
    checkpoint = np.full(len(q), np.inf)
    eye = np.eye(rows)
    for iteration in range(iterations):
        index = np.flatnonzero(active)
        if not len(index):
            break
        rotation, position, origins, axes = chain.forward(q[index])
        error = positions[index] - position
        position_error = np.linalg.norm(error, axis=1)
        done = position_error < position_tol_m
        if rotations is not None:
            spin = _log3(rotations[index] @ np.swapaxes(rotation, 1, 2))
            error = np.concatenate([error, spin], axis=1)
            done &= np.linalg.norm(spin, axis=1) < rotation_tol_rad
        converged[index[done]] = True
        size = np.linalg.norm(error, axis=1)
        stuck = np.zeros(len(index), bool)
        if iteration % _STALL_ITERATIONS == 0:
            stuck = size > 0.5 * checkpoint[index]
            checkpoint[index] = size
        active[index[done | stuck]] = False
        go = ~(done | stuck)
        index, error, size = index[go], error[go], size[go]
        if not len(index):
            break
        lever = position[go][:, None] - origins[go]
        jacobian = np.cross(axes[go], lever).transpose(0, 2, 1)  # (k, 3, 6) linear rows
        if rotations is not None:
            jacobian = np.concatenate([jacobian, axes[go].transpose(0, 2, 1)], axis=1)
        lam = (damping * np.minimum(1.0, 10 * size)) ** 2
        normal = jacobian @ jacobian.transpose(0, 2, 1) + lam[:, None, None] * eye
        step = (jacobian.transpose(0, 2, 1) @ np.linalg.solve(normal, error[..., None]))[..., 0]
        q[index] = np.clip(q[index] + step, chain.lower, chain.upper)
    return q, converged


def _log3(rotation: np.ndarray) -> np.ndarray:
    """(n, 3) rotation vectors (axis times angle) of (n, 3, 3) rotation matrices."""
    cos = np.clip((np.trace(rotation, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    angle = np.arccos(cos)
    skew = np.stack(
        [
            rotation[:, 2, 1] - rotation[:, 1, 2],
            rotation[:, 0, 2] - rotation[:, 2, 0],
            rotation[:, 1, 0] - rotation[:, 0, 1],
        ],
        axis=1,
    )
    sin = np.sin(angle)
    small = sin < 1e-6
    factor = np.where(small, 0.5, angle / (2 * np.where(small, 1.0, sin)))
    out = skew * factor[:, None]
    near_pi = small & (cos < 0)
    if near_pi.any():  # the skew part vanishes at pi: the axis is the column of R + I with the largest norm
        plus = (rotation[near_pi] + np.eye(3)) / 2
        k = np.argmax(np.diagonal(plus, axis1=1, axis2=2), axis=1)
        axis = plus[np.arange(len(k)), :, k]
        out[near_pi] = axis / np.linalg.norm(axis, axis=1, keepdims=True) * angle[near_pi, None]
    return out
