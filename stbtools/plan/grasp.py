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

from dataclasses import dataclass

import numpy as np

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


def grasp_candidates(
    target: np.ndarray,
    obstacles: np.ndarray,
    camera_position: np.ndarray,
    gripper: Gripper,
    max_opening_m: float,
    jaw_clearance_m: float = 0.005,
    approach_m: float = 0.07,
    max_approach_deg: float = 60.0,
    directions: int = 96,
    centre: np.ndarray | None = None,
    reached: list[tuple[np.ndarray, np.ndarray]] = (),  # type: ignore[assignment]
    rolls: int = 4,
) -> list[GraspCandidate]:
    """Ranked grasp candidates for a berry.

    Parameters
    ----------
    target : (n, 3) float, the target's cloud, metres, base frame.
    obstacles : (m, 3) float, every obstacle point, metres, base frame (may be empty).
    camera_position : (3,) float, the camera centre in the base frame, metres.
    gripper : finger length and thickness, palm size (its ``opening_m`` is ignored).
    max_opening_m : the widest the jaws open, metres.
    jaw_clearance_m : gap left between each jaw and the berry when open, metres.
    approach_m : length of the straight approach before the grasp, metres (the corridor's length).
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
    candidates = []
    known = [(x, None, None) for x in _sphere(directions)] + [(r[:, 0], r[:, 1], q) for r, q in reached]
    for x, own, seed_q in known:
        facing = float(x @ view)
        if facing < np.cos(np.radians(max_approach_deg)):
            continue
        across = np.cross(long_axis, x)
        if np.linalg.norm(across) < 1e-3:  # approaching along the long axis: any closing direction
            across = np.cross(x, [1.0, 0.0, 0.0] if abs(x[0]) < 0.9 else [0.0, 1.0, 0.0])
        across /= np.linalg.norm(across)
        closings = [np.cos(a) * across + np.sin(a) * np.cross(x, across) for a in np.pi * np.arange(rolls) / rolls]
        for y in closings + ([] if own is None else [own]):
            extent = centred @ y
            width = float(extent.max() - extent.min())
            # The jaws open symmetrically about the TCP: wide enough for the side farther from it.
            opening = 2 * (float(np.abs((target - centre) @ y).max()) + jaw_clearance_m)
            if opening > max_opening_m:
                continue
            pose = np.eye(4)
            pose[:3, :3] = np.stack([x, y, np.cross(x, y)], axis=1)
            pose[:3, 3] = centre
            clearance = _corridor_clearance(obstacles, pose, gripper, opening, approach_m)
            # Clearance counts up to 2 cm (beyond that a neighbour is no concern); then a direction
            # the arm is known to reach, then straightness, then jaws closing across the long axis.
            score = (
                min(clearance, 0.02)
                + 0.004 * (seed_q is not None)
                + 0.002 * facing
                - 0.001 * (1 - abs(float(y @ across)))
            )
            candidates.append(GraspCandidate(pose, opening, width, clearance, score, seed_q))
    return sorted(candidates, key=lambda c: -c.score)


def _corridor_clearance(
    points: np.ndarray, pose: np.ndarray, gripper: Gripper, opening_m: float, approach_m: float
) -> float:
    """Distance, metres, from (m, 3) points to the box the open gripper sweeps on its straight
    approach to ``pose`` (negative: a point inside, by its depth; +inf with no points)."""
    if not len(points):
        return float("inf")
    local = (points - pose[:3, 3]) @ pose[:3, :3]
    tip = gripper.finger_length_m - gripper.tcp_x_m
    back = gripper.tcp_x_m + PIVOT_X_M + approach_m
    low = np.array([-back, -(opening_m / 2 + gripper.finger_thickness_m), -gripper.palm_height_m / 2])
    high = np.array([tip, opening_m / 2 + gripper.finger_thickness_m, gripper.palm_height_m / 2])
    outside = np.maximum(np.maximum(low - local, local - high), 0.0)
    distance = np.linalg.norm(outside, axis=1)
    inside = distance == 0
    if inside.any():  # depth of the deepest point inside the box
        depth = np.minimum(local[inside] - low, high - local[inside]).min(axis=1)
        return -float(depth.max())
    return float(distance.min())


def _sphere(count: int) -> np.ndarray:
    """(count, 3) unit vectors spread evenly over the sphere (Fibonacci)."""
    i = np.arange(count) + 0.5
    polar = np.arccos(1 - 2 * i / count)
    azimuth = np.pi * (1 + 5**0.5) * i
    return np.stack([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), np.cos(polar)], axis=1)
