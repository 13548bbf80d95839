"""Rendering a sampled scene with Open3D's RaycastingScene: ideal depth, object and instance ids,
the cosine of incidence, and simple shaded colour.

One ray per pixel through the pixel centre of the pinhole camera at the origin (OpenCV axes), with
direction ((u - cx) / fx, (v - cy) / fy, 1): the hit distance in units of that direction is the
depth z itself.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from stbtools.synth.scene import ALBEDO, Scene
from stbtools.types import Camera


@dataclass(frozen=True, eq=False)
class Render:
    """What the camera sees: ``depth_m`` (h, w) float64 metres (0 = no hit), ``object_index``
    (h, w) int32 into ``scene.objects`` (-1 = no hit), ``instance_ids`` (h, w) int32 (k = berry k,
    0 = not a berry), ``cosine`` (h, w) of the angle between view ray and surface normal, and
    ``rgb`` (h, w, 3) uint8."""

    depth_m: np.ndarray
    object_index: np.ndarray
    instance_ids: np.ndarray
    cosine: np.ndarray
    rgb: np.ndarray


@functools.lru_cache(maxsize=4)
def camera_rays(camera: Camera) -> np.ndarray:
    """(h, w, 6) float32 rays (origin, direction with z = 1) through the pixel centres."""
    u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
    rays = np.zeros((camera.height, camera.width, 6), np.float32)
    rays[..., 3] = (u - camera.cx) / camera.fx
    rays[..., 4] = (v - camera.cy) / camera.fy
    rays[..., 5] = 1.0
    rays.setflags(write=False)
    return rays


def raycasting_scene(scene: Scene):
    """An Open3D RaycastingScene holding every object of ``scene``; geometry id i is object i."""
    import open3d as o3d

    raycaster = o3d.t.geometry.RaycastingScene()
    for obj in scene.objects:
        raycaster.add_triangles(obj.mesh.vertices.astype(np.float32), obj.mesh.faces.astype(np.uint32))
    return raycaster


def cast(scene: Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cast one ray per pixel: depth (h, w) float64 metres (0 = no hit), object index (h, w)
    int32 (-1 = no hit), cosine of incidence (h, w) float64."""
    import open3d as o3d

    rays = camera_rays(scene.camera)
    hits = raycasting_scene(scene).cast_rays(o3d.core.Tensor(rays))
    t = hits["t_hit"].numpy()
    hit = np.isfinite(t)
    index = np.where(hit, hits["geometry_ids"].numpy().view(np.int32), -1)
    normals = hits["primitive_normals"].numpy()
    cosine = np.abs(np.einsum("...i,...i->...", normals, rays[..., 3:])) * _inverse_ray_length(scene.camera)
    return np.where(hit, t, 0.0).astype(np.float64), index, np.where(hit, cosine, 1.0)


@functools.lru_cache(maxsize=4)
def _inverse_ray_length(camera: Camera) -> np.ndarray:
    rays = camera_rays(camera)
    return 1.0 / np.linalg.norm(rays[..., 3:], axis=-1)


def render(scene: Scene, rng: np.random.Generator) -> Render:
    """Render a scene: ray-cast it, then shade each pixel as albedo * (0.3 + 0.7 cos) under a
    light at the camera, with a little seeded sensor noise; nothing hit is black."""
    depth, index, cosine = cast(scene)
    berry_of = np.array([o.berry if o.kind == "berry" else 0 for o in scene.objects] + [0], np.int32)
    albedo = np.array([ALBEDO[o.material] for o in scene.objects] + [(0, 0, 0)], np.float32)
    # Brightness noise per pixel (the colour sensor's), the same in the three channels.
    light = (0.3 + 0.7 * cosine).astype(np.float32)[..., None]
    noise = np.float32(2.5) * rng.standard_normal(cosine.shape, dtype=np.float32)[..., None] + np.float32(0.5)
    rgb = np.clip(albedo[index] * light + noise, 0, 255).astype(np.uint8)  # index -1 picks black
    return Render(depth, index, berry_of[index], cosine, rgb)
