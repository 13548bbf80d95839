"""Analytic RGB-D scenes: ellipsoid berries and leaves in front of a wall, seen by a simulated D435i.

Ray-ellipsoid intersection is exact, so every pixel's true surface is known: these scenes are the
known-answer fixtures of the denoise and segment stages and the data of the built-in demo.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from stbtools.synth.sensor import SensorConfig, simulate_depth
from stbtools.types import Camera, Ellipsoid, Frame

# Colours (RGB) of the simulated materials, before Lambertian shading.
_ALBEDO = {
    "ripe": (200, 28, 38),
    "unripe": (165, 205, 120),
    "leaf": (38, 105, 40),
    "wall": (172, 172, 166),
}

D435I_COLOUR_640 = Camera(640, 480, 612.0, 611.0, 314.0, 238.0, 1000.0)
D435I_COLOUR_1280 = Camera(1280, 720, 918.0, 916.0, 631.0, 357.0, 1000.0)


@dataclass(frozen=True, eq=False)
class SyntheticFrame:
    """A rendered frame with its ground truth: ``instance_ids`` (h, w) int32 (0 = not a berry,
    k = ``berries[k-1]``), the berries, the leaves, and the ideal (noise-free) depth in metres."""

    frame: Frame
    instance_ids: np.ndarray
    berries: list[Ellipsoid]
    leaves: list[Ellipsoid] = field(default_factory=list)
    true_depth_m: np.ndarray | None = None


def render_ellipsoids(
    bodies: list[Ellipsoid], camera: Camera, wall_z_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray-cast ellipsoids in front of a fronto-parallel wall.

    Returns depth (h, w) float64 metres, body index (h, w) int32 (-1 = wall) and the cosine of the
    angle of incidence (h, w).
    """
    h, w = camera.height, camera.width
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], -1)
    depth = np.full((h, w), wall_z_m)
    index = np.full((h, w), -1, np.int32)
    cosine = 1.0 / np.linalg.norm(rays, axis=-1)
    for k, body in enumerate(bodies):
        rows, cols = _screen_box(body, camera)
        d = rays[rows, cols]
        # Map to the unit sphere: q = A (t d - c), A = diag(1/r) R^T; solve |q| = 1 for t.
        A = (body.rotation / body.semi_axes_m).T
        ad = d @ A.T
        ac = A @ body.centre_m
        a = np.einsum("...i,...i", ad, ad)
        b = ad @ ac
        disc = b * b - a * (ac @ ac - 1.0)
        t = np.where(disc > 0, (b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)  # z of the hit
        nearer = (t > 0) & (t < depth[rows, cols])
        if not nearer.any():
            continue
        p = np.where(nearer, t, 1.0)[..., None] * d
        normal = (p - body.centre_m) @ (A.T @ A)  # gradient of the implicit function
        cos = np.abs(np.einsum("...i,...i", normal, d)) / (np.linalg.norm(normal, axis=-1) * np.linalg.norm(d, axis=-1))
        depth[rows, cols] = np.where(nearer, t, depth[rows, cols])
        index[rows, cols] = np.where(nearer, k, index[rows, cols])
        cosine[rows, cols] = np.where(nearer, cos, cosine[rows, cols])
    return depth, index, cosine


def _screen_box(body: Ellipsoid, camera: Camera) -> tuple[slice, slice]:
    """Pixel rows and columns that can see ``body`` (its bounding sphere, projected)."""
    cx, cy, cz = body.centre_m
    radius = float(body.semi_axes_m.max())
    near = max(cz - radius, 1e-3)
    half_u, half_v = camera.fx * radius / near, camera.fy * radius / near
    u0, v0 = camera.project(body.centre_m)[0]
    cols = slice(int(np.clip(u0 - half_u - 2, 0, camera.width)), int(np.clip(u0 + half_u + 3, 0, camera.width)))
    rows = slice(int(np.clip(v0 - half_v - 2, 0, camera.height)), int(np.clip(v0 + half_v + 3, 0, camera.height)))
    return rows, cols


def shade(index: np.ndarray, cosine: np.ndarray, kinds: list[str], rng: np.random.Generator) -> np.ndarray:
    """(h, w, 3) uint8 RGB: Lambertian shading under a light at the camera, plus sensor noise."""
    albedo = np.array([_ALBEDO[k] for k in kinds] + [_ALBEDO["wall"]], np.float64)
    colour = albedo[index] * (0.35 + 0.65 * cosine[..., None])  # index -1 picks the wall
    colour += rng.normal(0.0, 3.0, colour.shape)
    return np.clip(np.rint(colour), 0, 255).astype(np.uint8)


def berry_scene(
    seed: int,
    camera: Camera = D435I_COLOUR_640,
    berries: int = 5,
    leaves: int = 3,
    unripe_fraction: float = 0.4,
    sensor: SensorConfig = SensorConfig(),
    frame_id: str = "000000",
) -> SyntheticFrame:
    """A seeded scene: hanging berries 0.30 to 0.50 m from the camera, leaves in front of some of
    them, a wall 0.30 m behind; rendered and passed through the D435i sensor model."""
    rng = np.random.default_rng(seed)
    fruit: list[Ellipsoid] = []
    while len(fruit) < berries:
        z = rng.uniform(0.30, 0.50)
        half_width_m = z * 0.8 * min(camera.cx / camera.fx, camera.cy / camera.fy)
        centre = np.array([rng.uniform(-half_width_m, half_width_m), rng.uniform(-0.6, 0.6) * half_width_m, z])
        width = rng.uniform(0.025, 0.035)
        axes = np.array([width / 2, width / 2 * rng.uniform(1.1, 1.3), width / 2 * rng.uniform(0.95, 1.05)])
        # Long axis (y) near vertical: berries hang from their stems.
        rotation = Rotation.from_euler("xyz", rng.normal(0.0, 0.25, 3)).as_matrix()
        if all(np.linalg.norm(centre - f.centre_m) > 0.045 for f in fruit):
            kind = "unripe" if rng.random() < unripe_fraction else "ripe"
            fruit.append(Ellipsoid(centre, axes, rotation, kind))
    foliage = []
    for target in rng.choice(len(fruit), size=min(leaves, len(fruit)), replace=False):
        berry = fruit[target]
        offset = rng.normal(0.0, 1.0, 2)
        offset = 0.022 * offset / np.linalg.norm(offset)  # cover part of the berry, not all of it
        centre = berry.centre_m + np.array([offset[0], offset[1], -rng.uniform(0.03, 0.06)])
        axes = np.array([rng.uniform(0.014, 0.02), rng.uniform(0.009, 0.013), 0.0015])
        rotation = Rotation.from_euler(
            "xyz", [rng.normal(0, 0.3), rng.normal(0, 0.3), rng.uniform(0, np.pi)]
        ).as_matrix()
        foliage.append(Ellipsoid(centre, axes, rotation, "leaf"))
    bodies = fruit + foliage
    depth, index, cosine = render_ellipsoids(bodies, camera, wall_z_m=max(f.centre_m[2] for f in fruit) + 0.30)
    rgb = shade(index, cosine, [b.kind for b in bodies], rng)
    raw = simulate_depth(depth, camera, rng, sensor, incidence_cos=cosine)
    ids = np.where((index >= 0) & (index < len(fruit)), index + 1, 0).astype(np.int32)
    return SyntheticFrame(Frame(frame_id, rgb, raw, camera), ids, fruit, foliage, depth)
