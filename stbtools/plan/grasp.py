"""Grasp candidates from a target berry's cloud, ranked.

A candidate places the TCP at the berry's centre (the cloud's centroid unless a centre is given).
It approaches along a direction x from the camera's side (within ``max_approach_deg`` of the view
ray, since that is the side that was seen and the side the arm comes from): evenly spread
directions and the directions the arm is known to reach the centre with. The jaws close along y,
``rolls`` directions about x from across the berry's principal (long) axis to along it. The jaw
opening is twice the berry's farthest extent from the TCP along y plus a clearance on each side; a
candidate whose opening exceeds the gripper's is dropped. Candidates are ranked by the clearance of
the gripper's approach corridor from the obstacle points (the open side, away from neighbours),
then by whether the arm is known to reach them, how straight they come from the camera, and how
squarely the jaws close across the long axis.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from stbtools.plan.robot import PIVOT_X_M, Gripper


@dataclass(frozen=True, eq=False)
class GraspCandidate:
    """``pose`` (4, 4): TCP in the base frame at the grasp (columns: approach x, closing y, z,
    position); ``opening_m`` the jaw opening to approach with; ``width_m`` the berry's extent
    between the jaws; ``clearance_m`` the obstacle points' distance from the approach corridor
    (negative: inside it); ``score`` the ranking key (higher first)."""

    pose: np.ndarray
    opening_m: float
    width_m: float
    clearance_m: float
    score: float
    seed_q: np.ndarray | None = None
    """Joint values known to put the TCP at this grasp's position with this approach (an IK
    start close to a solution), or None."""
    preference: float = 0.0
    """The ranking's tie-breaks, metres of clearance: a direction the arm is known to reach, then
    straightness, then jaws closing across the long axis."""
    exact: bool = False
    """``seed_q`` puts the TCP at this very pose (a reaching configuration's own grasp)."""


def grasp_candidates(
    target: np.ndarray,
    camera_position: np.ndarray,
    max_opening_m: float,
    jaw_clearance_m: float = 0.005,
    max_approach_deg: float = 60.0,
    directions: int = 96,
    centre: np.ndarray | None = None,
    reached: list[tuple[np.ndarray, np.ndarray]] = (),  # type: ignore[assignment]
    rolls: int = 4,
) -> list[GraspCandidate]:
    """Grasp candidates for a berry, unranked (:func:`rank_grasps` orders them by the obstacles).

    Parameters
    ----------
    target : (n, 3) float, the target's cloud, metres, base frame.
    camera_position : (3,) float, the camera centre in the base frame, metres.
    max_opening_m : the widest the jaws open, metres.
    jaw_clearance_m : gap left between each jaw and the berry when open, metres.
    max_approach_deg : largest angle between the approach and the camera's view ray, degrees.
    directions : approach directions tried over the whole sphere (those facing away are dropped).
    centre : (3,) float, where the TCP grasps, metres, base frame (default: the cloud's centroid).
    reached : (TCP rotation (3, 3), joint values (6,)) pairs the arm is known to reach the centre
        with: their approach directions are tried besides the even ones, ranked a little higher
        (the arm gets there), with their own closing direction too and their joint values as the
        IK's start.
    rolls : closing directions tried per approach, evenly over 180 degrees from across the long axis.
    """
    centroid = target.mean(axis=0)
    centre = centroid if centre is None else np.asarray(centre, np.float64)
    centred = target - centroid
    long_axis = np.linalg.eigh(centred.T @ centred)[1][:, -1]
    view = centre - camera_position
    view /= np.linalg.norm(view)
    even = _sphere(directions)
    own = np.array([r[:, :2] for r, _ in reached]).reshape(-1, 3, 2)
    x = np.concatenate([even, own[:, :, 0]])
    facing = x @ view
    keep = facing >= np.cos(np.radians(max_approach_deg))
    x, facing = x[keep], facing[keep]
    known = np.concatenate([np.zeros(len(even), bool), np.ones(len(own), bool)])[keep]
    seeds_of = [None] * len(even) + [q for _, q in reached]
    seed_index = np.flatnonzero(keep)
    across = np.cross(long_axis, x)
    along = np.linalg.norm(across, axis=1) < 1e-3  # approaching along the long axis: any closing direction
    helper = np.where(np.abs(x[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    across[along] = np.cross(x[along], helper[along])
    across /= np.linalg.norm(across, axis=1, keepdims=True)
    angles = np.pi * np.arange(rolls) / rolls
    # (d, rolls + 1, 3): the rolled closing directions of each approach, then its own (reached ones only).
    closing = (
        np.cos(angles)[None, :, None] * across[:, None] + np.sin(angles)[None, :, None] * np.cross(x, across)[:, None]
    )
    closing = np.concatenate([closing, np.concatenate([np.zeros((len(even), 3)), own[:, :, 1]])[keep][:, None]], axis=1)
    # A reaching configuration's approach is tried with its own closing direction only (the rolls of
    # it would need IK of their own; the even directions have those).
    valid = np.zeros(closing.shape[:2], bool)
    valid[~known, :rolls] = True
    valid[:, rolls] = known
    d, k = np.nonzero(valid)
    y = closing[d, k]
    hull = _hull(target[:: max(1, len(target) // 1000)])  # extents along any direction are the hull vertices' extents
    extent = (hull - centroid) @ y.T  # (h, c)
    # The jaws open symmetrically about the TCP: wide enough for the side farther from it.
    openings = 2 * (np.abs((hull - centre) @ y.T).max(axis=0) + jaw_clearance_m)
    fits = openings <= max_opening_m
    d, k, y, openings, widths = d[fits], k[fits], y[fits], openings[fits], np.ptp(extent[:, fits], axis=0)
    poses = np.broadcast_to(np.eye(4), (len(d), 4, 4)).copy()
    poses[:, :3, 0], poses[:, :3, 1], poses[:, :3, 2], poses[:, :3, 3] = x[d], y, np.cross(x[d], y), centre
    seeds = [seeds_of[seed_index[i]] for i in d]
    # A direction the arm is known to reach, then straightness, then jaws closing across the long axis.
    bonus = 0.004 * known[d] + 0.002 * facing[d] - 0.001 * (1 - np.abs((y * across[d]).sum(axis=1)))
    return [
        GraspCandidate(p, float(o), float(w), np.inf, float(b), q, float(b), bool(e))
        for p, o, w, b, q, e in zip(poses, openings, widths, bonus, seeds, k == rolls)
    ]


def rank_grasps(
    candidates: list[GraspCandidate], obstacles: np.ndarray, gripper: Gripper, approach_m: float = 0.07
) -> list[GraspCandidate]:
    """The candidates best first, each with its ``clearance_m`` from (m, 3) obstacle points (metres,
    base frame; may be empty) along a straight approach of ``approach_m`` and its ``score``: the
    clearance up to 2 cm (beyond that a neighbour is no concern), plus its ``preference``."""
    if not candidates:
        return []
    poses = np.array([c.pose for c in candidates])
    clearance = _corridor_clearance(obstacles, poses, gripper, np.array([c.opening_m for c in candidates]), approach_m)
    ranked = [
        replace(c, clearance_m=float(d), score=min(float(d), 0.02) + c.preference)
        for c, d in zip(candidates, clearance)
    ]
    return sorted(ranked, key=lambda c: -c.score)


def _corridor_clearance(
    points: np.ndarray, poses: np.ndarray, gripper: Gripper, openings: np.ndarray, approach_m: float
) -> np.ndarray:
    """(c,) distances, metres, from (m, 3) points to the box the open gripper sweeps on its straight
    approach to each of (c, 4, 4) ``poses`` opened to (c,) ``openings`` (negative: a point inside,
    by its depth; +inf with no points near)."""
    tip = gripper.finger_length_m - gripper.tcp_x_m
    back = gripper.tcp_x_m + PIVOT_X_M + approach_m
    half_width = openings / 2 + gripper.finger_thickness_m
    # Only points within the box's reach of the centre can matter.
    reach = float(np.linalg.norm([back, half_width.max(), gripper.palm_height_m / 2]))
    centre = poses[0, :3, 3]
    points = points[np.linalg.norm(points - centre, axis=1) <= reach + 0.03] if len(points) else points
    if not len(points):
        return np.full(len(poses), np.inf)
    # Every candidate shares the centre: one product gives each point in every candidate's frame.
    rotations = poses[:, :3, :3].transpose(1, 2, 0).reshape(3, -1).astype(np.float32)  # columns x, y, z per axis
    local = (points - centre).astype(np.float32) @ rotations
    c = len(poses)
    # Per axis, how far each point is outside the box (negative: inside), (m, c); the box is
    # centred (tip - back) / 2 along x.
    ox = np.abs(local[:, :c] - np.float32((tip - back) / 2)) - np.float32((tip + back) / 2)
    oy = np.abs(local[:, c : 2 * c]) - half_width.astype(np.float32)
    oz = np.abs(local[:, 2 * c :]) - np.float32(gripper.palm_height_m / 2)
    inside = np.maximum(np.maximum(ox, oy), oz)  # a point inside: minus its depth
    deepest = np.where(inside < 0, inside, np.inf).min(axis=0)
    # The distance from outside only where no point is inside (in place: these arrays are large).
    clear = np.flatnonzero(deepest == np.inf)
    if len(clear):
        squares = [np.square(np.maximum(o[:, clear], 0)) for o in (ox, oy, oz)]
        outside = squares[0]
        outside += squares[1]
        outside += squares[2]
        deepest[clear] = np.sqrt(outside).min(axis=0)
    return deepest.astype(np.float64)


def _hull(points: np.ndarray) -> np.ndarray:
    """The (h, 3) vertices of the points' convex hull (all the points when they span no volume)."""
    try:
        return points[ConvexHull(points).vertices]
    except QhullError:
        return points


def _sphere(count: int) -> np.ndarray:
    """(count, 3) unit vectors spread evenly over the sphere (Fibonacci)."""
    i = np.arange(count) + 0.5
    polar = np.arccos(1 - 2 * i / count)
    azimuth = np.pi * (1 + 5**0.5) * i
    return np.stack([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), np.cos(polar)], axis=1)
