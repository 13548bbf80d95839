"""RRT-Connect in joint space, seeded per call and bounded by an iteration budget (with an
optional wall-clock limit for live use), and a greedy shortcut of its path.

OMPL's sampler draws from one process-wide generator that can be seeded only once, so the same
search gives another path depending on what the process planned before (and on how many workers
share the samples): these searches take their own ``numpy.random.Generator`` instead, and the same
inputs and seed give the same path in any process.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

Valid = Callable[[np.ndarray], bool]
MotionValid = Callable[[np.ndarray, np.ndarray], bool]


class _Tree:
    """Nodes (k, d) with their parents, grown in a preallocated array."""

    def __init__(self, root: np.ndarray, capacity: int):
        self.nodes = np.empty((capacity + 1, len(root)))
        self.parents = np.empty(capacity + 1, np.int64)
        self.nodes[0], self.parents[0], self.size = root, -1, 1

    def nearest(self, q: np.ndarray) -> int:
        return int(np.argmin(((self.nodes[: self.size] - q) ** 2).sum(axis=1)))

    def add(self, q: np.ndarray, parent: int) -> int:
        self.nodes[self.size], self.parents[self.size] = q, parent
        self.size += 1
        return self.size - 1

    def branch(self, index: int) -> list[np.ndarray]:
        """Nodes from ``index`` back to the root."""
        out = []
        while index >= 0:
            out.append(self.nodes[index].copy())
            index = int(self.parents[index])
        return out


def rrt_connect(
    start: np.ndarray,
    goal: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    valid: Valid,
    motion_valid: MotionValid,
    rng: np.random.Generator,
    iterations: int = 3000,
    range_rad: float = 0.5,
    time_limit_s: float = 0.0,
) -> np.ndarray | None:
    """(m, d) path from ``start`` to ``goal`` (both valid) whose every motion passes
    ``motion_valid``, or None when ``iterations`` samples (or ``time_limit_s`` seconds, when above 0)
    found none.

    Each iteration draws a uniform sample within [lower, upper], extends one tree towards it by at
    most ``range_rad`` (Euclidean, radians), and then grows the other tree towards the new node until
    it connects or is blocked; the trees swap roles every iteration (Kuffner and LaValle, 2000).
    """
    start, goal = np.asarray(start, np.float64), np.asarray(goal, np.float64)
    capacity = 2 * iterations + 2
    trees = [_Tree(start, capacity), _Tree(goal, capacity)]
    deadline = time.perf_counter() + time_limit_s if time_limit_s > 0 else None
    for _ in range(iterations):
        if deadline is not None and time.perf_counter() > deadline:
            return None
        grow, other = trees
        sample = rng.uniform(lower, upper)
        new = _extend(grow, sample, range_rad, valid, motion_valid)
        if new is not None:
            reached = _connect(other, grow.nodes[new], range_rad, valid, motion_valid)
            if reached is not None:
                a, b = grow.branch(new), other.branch(reached)
                path = a[::-1] + b if grow is trees[0] else b[::-1] + a
                return np.array(path if np.array_equal(path[0], start) else path[::-1])
        trees.reverse()
    return None


def _extend(tree: _Tree, target: np.ndarray, range_rad: float, valid: Valid, motion_valid: MotionValid) -> int | None:
    """One step of ``tree`` from its node nearest ``target`` towards it; the new node's index or None."""
    near = tree.nearest(target)
    origin = tree.nodes[near]
    step = target - origin
    length = float(np.linalg.norm(step))
    if length < 1e-12:
        return None
    q = origin + step * min(1.0, range_rad / length)
    if not valid(q) or not motion_valid(origin, q):
        return None
    return tree.add(q, near)


def _connect(tree: _Tree, target: np.ndarray, range_rad: float, valid: Valid, motion_valid: MotionValid) -> int | None:
    """Grow ``tree`` towards ``target`` step by step; the index of the node at ``target``, or None
    when a step is blocked."""
    while True:
        new = _extend(tree, target, range_rad, valid, motion_valid)
        if new is None:
            return None
        if np.allclose(tree.nodes[new], target, atol=1e-12):
            return new


def shortcut(path: np.ndarray, motion_valid: MotionValid) -> np.ndarray:
    """The (m, d) path with every waypoint dropped that a direct motion can skip: from each kept
    waypoint, the farthest later one it reaches directly is kept next (greedy, deterministic)."""
    points = [np.asarray(q, np.float64) for q in path]
    kept, i = [points[0]], 0
    while i < len(points) - 1:
        j = len(points) - 1
        while j > i + 1 and not motion_valid(points[i], points[j]):
            j -= 1
        kept.append(points[j])
        i = j
    return np.array(kept)
