"""Rendering a sampled scene with Open3D's RaycastingScene: ideal depth, object and instance ids,
the cosine of incidence, and simple shaded colour.

One ray per pixel through the pixel centre of the pinhole camera at the origin (OpenCV axes), with
direction ((u - cx) / fx, (v - cy) / fy, 1): the hit distance in units of that direction is the
depth z itself.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from stbtools.synth.scene import ALBEDO, SynthScene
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


def raycasting_scene(scene: SynthScene):
    """An Open3D RaycastingScene holding every object of ``scene``; geometry id i is object i."""
    import open3d as o3d

    raycaster = o3d.t.geometry.RaycastingScene()
    tensor = o3d.core.Tensor.from_numpy
    for obj in scene.objects:
        raycaster.add_triangles(tensor(obj.mesh.vertices.astype(np.float32)), tensor(obj.mesh.faces.astype(np.uint32)))
    return raycaster


def cast(scene: SynthScene, closed_form_background: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cast one ray per pixel: depth (h, w) float64 metres (0 = no hit), object index (h, w)
    int32 (-1 = no hit), cosine of incidence (h, w) float32.

    Open3D's ``cast_rays`` costs about the same per ray whatever the ray meets, and most of the
    image sees only the convex background plate; so only the rays inside the projected convex
    hulls of the other objects are cast, and the rest meet the plate in closed form. The result is
    that of casting every ray (``tests/test_synth.py`` compares the two); a scene where this does
    not hold (a non-convex background, an object behind the camera), or
    ``closed_form_background=False``, casts every ray.
    """
    camera = scene.camera
    background = [i for i, o in enumerate(scene.objects) if o.kind == "background"]
    region = _foreground_region(scene) if closed_form_background and len(background) == 1 else None
    planes = _convex_planes(scene.objects[background[0]].mesh) if region is not None else None
    units = _unit_directions(camera)  # (3, h * w)
    if region is None or planes is None:  # planes is None whenever region is
        cast = np.arange(camera.height * camera.width)
        depth = np.zeros(len(cast), np.float32)
        index = np.full(len(cast), -1, np.int32)
        cosine = np.zeros(len(cast), np.float32)
    else:  # every pixel meets the plate in closed form, then the foreground region is cast over it
        cast = np.flatnonzero(region)
        distance, cosine, hit = _convex_hits(planes, units)
        depth = np.where(hit, distance * units[2], np.float32(0))  # along the ray -> z
        index = np.where(hit, np.int32(background[0]), np.int32(-1))
    import open3d as o3d

    rays = o3d.core.Tensor.from_numpy(camera_rays(camera).reshape(-1, 6)[cast])
    hits = raycasting_scene(scene).cast_rays(rays)
    t = hits["t_hit"].numpy()
    depth[cast] = np.where(np.isfinite(t), t, 0.0)
    # Open3D's invalid geometry id is 0xFFFFFFFF, which read as int32 is the -1 of "no hit".
    index[cast] = hits["geometry_ids"].numpy().view(np.int32)
    # Open3D's normals are zero where nothing is hit: cosine 0.
    cosine[cast] = np.abs(np.einsum("ij,ji->i", hits["primitive_normals"].numpy(), units[:, cast]))
    shape = (camera.height, camera.width)
    return depth.astype(np.float64).reshape(shape), index.reshape(shape), cosine.reshape(shape)


def _foreground_region(scene: SynthScene) -> np.ndarray | None:
    """(h, w) bool: the pixels inside the projected convex hull of an object other than the
    background, grown by a pixel so that no pixel whose ray grazes an object is left out; None when
    an object reaches behind the camera."""
    camera = scene.camera
    region = np.zeros((camera.height, camera.width), np.uint8)
    for obj in scene.objects:
        if obj.kind == "background":
            continue
        v = obj.mesh.vertices
        if v[:, 2].min() <= 1e-6:
            return None
        uv = camera.project(v)
        # Sub-pixel vertices (4 fractional bits); far off-image ones are clamped, which keeps the hull convex.
        hull = cv2.convexHull(np.rint(np.clip(uv, -1e4, 1e4) * 16).astype(np.int32))
        cv2.fillConvexPoly(region, hull, 1, lineType=cv2.LINE_8, shift=4)
    return cv2.dilate(region, np.ones((3, 3), np.uint8)).view(bool)


def _convex_planes(mesh) -> tuple[np.ndarray, np.ndarray] | None:
    """The distinct face planes (unit outward normals (p, 3), offsets (p,)) of a convex mesh with
    the camera outside it; None when the mesh is not convex or holds the camera."""
    v = mesh.vertices[mesh.faces]
    normal = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    offset = np.einsum("ij,ij->i", normal, v[:, 0])
    planes = np.unique(np.round(np.column_stack([normal, offset]), 9), axis=0)
    tol = 1e-7 * max(1.0, float(np.abs(mesh.vertices).max()))
    if (mesh.vertices @ planes[:, :3].T - planes[:, 3] > tol).any() or (planes[:, 3] >= 0).all():
        return None
    return planes[:, :3], planes[:, 3]


def _convex_hits(planes, units: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rays from the origin along (3, k) float32 unit directions against a convex solid whose
    outward face normals are (p, 3) and offsets (p,): the distance to the hit along each ray (k,),
    the cosine of incidence there (k,) and whether the ray hits (k,).

    A ray enters a convex solid through the face of largest distance among those it crosses
    inwards, and only faces whose outside holds the origin give a positive one; the ray hits when
    that point lies on the inner side of every face.
    """
    normals, offsets = (np.asarray(a, np.float32) for a in planes)
    d = normals @ units  # (p, k) cosines with the outward normals: < 0 crossing a face inwards
    facing = np.flatnonzero(offsets < 0)
    with np.errstate(divide="ignore"):
        s = offsets[facing, None] / d[facing]  # > 0 exactly where the ray crosses that face inwards
    if len(facing) == 1:  # the usual case, a plate seen from the front: no per-ray choice of face
        distance, cosine = s[0], -d[facing[0]]
    else:
        entry = s.argmax(axis=0)
        rays = np.arange(d.shape[1])
        distance, cosine = s[entry, rays], -d[facing[entry], rays]
    hit = distance > 0
    for j, offset in enumerate(offsets):
        hit &= distance * d[j] <= offset + np.float32(1e-6) * (1 + abs(offset))
    return np.maximum(distance, 0), np.where(hit, cosine, 0), hit


@functools.lru_cache(maxsize=4)
def _unit_directions(camera: Camera) -> np.ndarray:
    """(3, h * w) float32 unit ray directions, for the cosine of incidence."""
    directions = camera_rays(camera).reshape(-1, 6)[:, 3:].T
    return np.ascontiguousarray(directions / np.linalg.norm(directions, axis=0))


def render(scene: SynthScene, rng: np.random.Generator) -> Render:
    """Render a scene: ray-cast it, then shade each pixel as albedo * (0.3 + 0.7 cos) under a
    light at the camera, with a little seeded sensor noise; nothing hit is black."""
    depth, index, cosine = cast(scene)
    # Index -1 (no hit) takes the last entry of these tables: background, black. np.take is several
    # times faster than fancy indexing here; the in-place float32 steps keep the shading cheap.
    berry_of = np.array([o.berry if o.kind == "berry" else 0 for o in scene.objects] + [0], np.int32)
    albedo = np.array([ALBEDO[o.material] for o in scene.objects] + [(0, 0, 0)], np.float32)
    shade = np.take(albedo, index, axis=0, mode="wrap")
    shade *= (np.float32(0.3) + np.float32(0.7) * cosine)[..., None]
    # Brightness noise per pixel (the colour sensor's), the same in the three channels.
    noise = rng.standard_normal(cosine.shape, dtype=np.float32)
    noise *= np.float32(2.5)
    noise += np.float32(0.5)
    shade += noise[..., None]
    np.clip(shade, 0, 255, out=shade)
    return Render(depth, index, np.take(berry_of, index, mode="wrap"), cosine, shade.astype(np.uint8))
