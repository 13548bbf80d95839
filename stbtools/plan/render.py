"""A picture of one judged grasp attempt: the arm at the grasp, its TCP's path, the target and the
other berries as they truly are, and the obstacles the planner knew (matplotlib, as the report's
other pictures; the same plan gives the same bytes)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stbtools.errors import InputError
from stbtools.io.clouds import read_npz
from stbtools.io.documents import read_plan
from stbtools.plan.collision import densify
from stbtools.plan.robot import Z1, Gripper
from stbtools.plan.world import find_scenes, load_world
from stbtools.report.plots import _figure, _save

# Two views of the base frame (x forward, y left, z up): from the side and from above.
VIEWS = (("side (x forward, z up)", 0, 2), ("above (x forward, y left)", 0, 1))


def render_attempt(plan_file: str | Path, scenes: str | Path, path: str | Path, size: float = 1.0) -> None:
    """Draw the attempt of ``plan_file`` (an evaluation's ``<scene>/<condition>/<target>/plan.json``,
    with its ``obstacles.npz`` beside it) in the world of ``scenes`` (the folder the evaluation
    read) to the PNG ``path``: true berries (the target red, berries it hit orange), the planner's
    obstacle voxels (berries blue, the scene cloud green), the TCP's path and the arm's collision
    shapes at the grasp, in mm about the target's true centre; the title gives the verdict."""
    plan_file = Path(plan_file)
    plan = read_plan(plan_file)
    if (plan.status != "planned" or plan.trajectory_rad is None or plan.grasp is None or plan.target_id is None
            or plan.obstacles is None):  # fmt: skip
        raise InputError("not a planned attempt (no trajectory to draw)", plan_file)
    sources = {s.name: s for s in find_scenes(Path(scenes))}
    if plan.scene not in sources:
        raise InputError(f"no scene {plan.scene!r} in {scenes}", plan_file)
    world = load_world(sources[plan.scene])
    target = plan.target_id
    verdict = plan.verdict
    robot = Z1(Gripper(opening_m=plan.grasp.opening_m, finger_length_m=plan.finger_length_m), world.camera_to_base)
    trajectory = np.asarray(plan.trajectory_rad, np.float64)
    centre = world.centre_base(target)
    obstacles = read_npz(plan_file.parent / plan.obstacles.file)
    voxel = float(np.asarray(obstacles["voxel_size_m"]).reshape(-1)[0])
    hit = set(verdict.hit_ids if verdict else ())
    tcp = np.array([robot.tcp_pose(q)[:3, 3] for q in densify(trajectory, 0.02)])
    shapes = _shape_points(robot, trajectory[-1])
    figure = _figure(10.0 * size, 4.8 * size, layout="constrained")
    for k, (name, u, v) in enumerate(VIEWS):
        ax = figure.add_subplot(1, 2, k + 1)

        def draw(points: np.ndarray, ax=ax, u=u, v=v, **style) -> None:
            local = 1e3 * (points - centre)
            ax.scatter(local[:, u], local[:, v], linewidths=0, **style)

        for group, colour in (("scene", "#2ca02c"), ("attached", "#2ca02c"), ("berries", "#1f77b4")):
            if len(obstacles[group]):
                draw((obstacles[group].astype(np.float64) + 0.5) * voxel, s=2 * size, c=colour, alpha=0.25)
        for berry, points in world.fruit.items():
            colour = "#d62728" if berry == target else "#ff7f0e" if berry in hit else "#7f7f7f"
            draw(robot.to_base(points[::4]), s=3 * size, c=colour, alpha=0.6 if berry == target else 0.35)
        draw(shapes, s=1.5 * size, c="#222222", alpha=0.5)
        local = 1e3 * (tcp - centre)
        ax.plot(local[:, u], local[:, v], c="#9467bd", lw=1.2 * size, label="TCP path")
        ax.set_xlim(-150, 150)
        ax.set_ylim(-110, 110)
        ax.set_aspect("equal")
        ax.set_title(name, fontsize=10)
        ax.set_xlabel("mm", fontsize=9)
        ax.tick_params(labelsize=8)
        ax.grid(alpha=0.2)
    outcome = "success" if verdict and verdict.success else f"failed: {verdict.cause if verdict else '?'}"
    if hit:
        outcome += f"; hit berr{'y' if len(hit) == 1 else 'ies'} {', '.join(map(str, sorted(hit)))}"
    if verdict and verdict.plant_parts:
        outcome += f"; touched {', '.join(verdict.plant_parts)}"
    figure.suptitle(f"{plan.scene} / {plan.condition or '?'} / berry {target}: {outcome}", fontsize=11)
    _save(figure, Path(path), tight=False)


def _shape_points(robot: Z1, q: np.ndarray, count: int = 400) -> np.ndarray:
    """(k, 3) points filling the local bounding box of each of the arm's collision shapes at ``q``
    (base frame): enough to see where the cylinders and the gripper's boxes are."""
    placements = robot.placements(q)
    grid = np.random.default_rng(0).uniform(-0.5, 0.5, (count, 3))
    out = []
    for shape, placement in zip(robot.shapes, placements):
        shape.computeLocalAABB()
        aabb = shape.aabb_local
        low, high = np.array(aabb.min_), np.array(aabb.max_)
        local = (low + high) / 2 + grid * (high - low)
        out.append(local @ np.asarray(placement.rotation).T + np.asarray(placement.translation))
    return np.concatenate(out)
