"""USD export of a sampled scene (usd-core): one ``.usda`` stage per scene that Isaac Sim opens.

The stage is readable text (prims, poses, attributes, camera) whose sublayer
``<frame>.geometry.usdc`` holds the meshes' points and faces in USD's binary crate format: as
text they would be most of a scene's bytes and its slowest output.

Stage: metres (``metersPerUnit = 1``), z up, default prim ``/World``. Each berry is a mesh at
``/World/Berries/berry_<id>`` in its template coordinates with its pose as the transform, carrying
``stbtools:instanceId`` (the id of the instance masks) and ``stbtools:label`` (ripeness); the other parts
(calyces, stems, leaves, background) are meshes under ``/World/Plant`` in world coordinates; the
camera ``/World/Camera`` has the intrinsics of ``camera.json``: USD cameras look along -z with
+y up, so its transform is the OpenCV camera's with y and z flipped. Where the scene places the
arm, ``/World/Robot`` is an Xform at the arm's base pose, and each support half-space is a plane
``/World/Robot/Supports/<name>`` (``UsdGeom.Plane``, axis z, in the base frame, its solid side
below), with ``stbtools:offset`` its height.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stbtools.errors import InputError
from stbtools.geometry import transform_points
from stbtools.io.atomic import atomic_write, write_bytes
from stbtools.optional import require
from stbtools.synth.scene import ALBEDO, SynthScene
from stbtools.types import Camera, Mesh, Support

# USD camera axes from OpenCV camera axes: x stays, y and z flip.
OPENCV_TO_USD_CAMERA = np.diag([1.0, -1.0, -1.0, 1.0])
# Film width in tenths of a scene unit (USD's "millimetres"); any value works, the focal length follows.
HORIZONTAL_APERTURE = 20.955


def camera_apertures(camera: Camera) -> dict[str, float]:
    """USD camera attributes reproducing the pinhole intrinsics: fov_x = 2 atan(w / (2 fx)), and
    the principal point (cx, cy) of pixel centres as aperture offsets."""
    h_ap = HORIZONTAL_APERTURE
    focal = camera.fx * h_ap / camera.width
    v_ap = focal * camera.height / camera.fy
    return {
        "focalLength": focal,
        "horizontalAperture": h_ap,
        "verticalAperture": v_ap,
        "horizontalApertureOffset": (camera.width / 2 - camera.cx - 0.5) * h_ap / camera.width,
        "verticalApertureOffset": (camera.cy + 0.5 - camera.height / 2) * v_ap / camera.height,
    }


def write_stage(path: str | Path, scene: SynthScene, frame_id: str) -> None:
    """Write ``scene`` as a USD text stage and its geometry sublayer next to it (both atomically,
    the geometry first; the same scene gives the same bytes)."""
    require("pxr", "usd")
    from pxr import Gf, Sdf, Usd, UsdGeom, Vt

    path = Path(path)
    geometry_path = path.with_name(f"{path.stem}.geometry.usdc")
    stage = Usd.Stage.CreateInMemory()
    geometry = Usd.Stage.CreateInMemory(geometry_path.name)  # its own stage: only "over" opinions
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    world.GetPrim().SetCustomDataByKey("stbtools:frame", frame_id)

    def mesh(prim_path: str, vertices: np.ndarray, faces: np.ndarray, material: str) -> UsdGeom.Mesh:
        shape = UsdGeom.Mesh(geometry.OverridePrim(prim_path))
        shape.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(vertices.astype(np.float32)))
        shape.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
        shape.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(faces.reshape(-1).astype(np.int32)))
        geom = UsdGeom.Mesh.Define(stage, prim_path)
        geom.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        geom.CreateDisplayColorAttr([Gf.Vec3f(*(c / 255 for c in ALBEDO[material]))])
        return geom

    UsdGeom.Scope.Define(stage, "/World/Berries")
    for berry in scene.berries:
        geom = mesh(f"/World/Berries/berry_{berry.id:03d}", berry.template.vertices, berry.template.faces, berry.colour)
        geom.AddTransformOp().Set(_gf_matrix(scene.world_from_camera @ berry.pose))
        prim = geom.GetPrim()
        prim.CreateAttribute("stbtools:instanceId", Sdf.ValueTypeNames.Int).Set(berry.id)
        prim.CreateAttribute("stbtools:label", Sdf.ValueTypeNames.String).Set(berry.label)
        prim.CreateAttribute("stbtools:colour", Sdf.ValueTypeNames.String).Set(berry.colour)
    UsdGeom.Scope.Define(stage, "/World/Plant")
    world_from_camera = scene.world_from_camera
    for i, obj in enumerate(o for o in scene.objects if o.kind != "berry"):
        world_vertices = transform_points(world_from_camera, obj.mesh.vertices)
        geom = mesh(f"/World/Plant/{obj.kind}_{i:03d}", world_vertices, obj.mesh.faces, obj.material)
        geom.GetPrim().CreateAttribute("stbtools:kind", Sdf.ValueTypeNames.String).Set(obj.kind)
        if obj.berry:
            geom.GetPrim().CreateAttribute("stbtools:berry", Sdf.ValueTypeNames.Int).Set(obj.berry)

    if scene.camera_to_base is not None:
        robot = UsdGeom.Xform.Define(stage, "/World/Robot")
        robot.AddTransformOp().Set(_gf_matrix(world_from_camera @ np.linalg.inv(scene.camera_to_base)))
        UsdGeom.Scope.Define(stage, "/World/Robot/Supports")
        for k, support in enumerate(scene.supports):
            plane = UsdGeom.Plane.Define(stage, f"/World/Robot/Supports/support_{k:02d}")
            plane.CreateAxisAttr(UsdGeom.Tokens.z)
            plane.CreateWidthAttr(4.0)
            plane.CreateLengthAttr(4.0)
            plane.AddTransformOp().Set(_gf_matrix(_plane_pose(support)))
            prim = plane.GetPrim()
            prim.CreateAttribute("stbtools:support", Sdf.ValueTypeNames.String).Set(support.name)
            prim.CreateAttribute("stbtools:offset", Sdf.ValueTypeNames.Double).Set(support.offset)

    cam = UsdGeom.Camera.Define(stage, "/World/Camera")
    cam.AddTransformOp().Set(_gf_matrix(world_from_camera @ OPENCV_TO_USD_CAMERA))
    for name, value in camera_apertures(scene.camera).items():
        cam.GetPrim().GetAttribute(name).Set(float(value))
    cam.CreateClippingRangeAttr(Gf.Vec2f(0.01, 100.0))
    cam.GetPrim().CreateAttribute("stbtools:resolution", Sdf.ValueTypeNames.Int2).Set(
        Gf.Vec2i(scene.camera.width, scene.camera.height)
    )
    with atomic_write(geometry_path, suffix=".usdc") as handle:
        handle.close()  # USD writes the crate file itself, by name
        geometry.GetRootLayer().Export(handle.name)
    # The sublayer goes on a copy of the root layer, which no stage composes (the in-memory stage
    # could not find the file).
    root = Sdf.Layer.CreateAnonymous(".usda")
    root.TransferContent(stage.GetRootLayer())
    root.subLayerPaths.append(f"./{geometry_path.name}")
    write_bytes(path, root.ExportToString().encode())


def _plane_pose(support: Support) -> np.ndarray:
    """(4, 4) pose of a support's plane in the base frame: its z the outward normal, its origin the
    point of the plane nearest the base's origin."""
    z = np.asarray(support.normal, np.float64)
    x = np.cross([0.0, 1.0, 0.0] if abs(z[1]) < 0.9 else [1.0, 0.0, 0.0], z)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    pose[:3, 3] = z * support.offset
    return pose


def _gf_matrix(matrix: np.ndarray):
    from pxr import Gf

    # USD matrices act on row vectors: the transpose of the column-vector convention used here.
    return Gf.Matrix4d(*np.asarray(matrix, np.float64).T.reshape(-1).tolist())


def read_stage_berries(path: str | Path) -> tuple[np.ndarray, dict[int, tuple[str, np.ndarray]], dict[str, float]]:
    """Read back a stage written by :func:`write_stage`.

    Returns
    -------
    world_from_camera : (4, 4) OpenCV camera pose in the world.
    berries : instance id -> (label, (4, 4) object-to-camera pose).
    camera : the camera's aperture attributes (see :func:`camera_apertures`).
    """
    require("pxr", "usd")
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(path))
    cam = UsdGeom.Camera(stage.GetPrimAtPath("/World/Camera"))
    world_from_usd = np.array(cam.ComputeLocalToWorldTransform(Usd.TimeCode.Default())).T
    world_from_camera = world_from_usd @ OPENCV_TO_USD_CAMERA
    camera_from_world = np.linalg.inv(world_from_camera)
    berries = {}
    for prim in stage.GetPrimAtPath("/World/Berries").GetChildren():
        world_from_object = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default())).T
        berries[prim.GetAttribute("stbtools:instanceId").Get()] = (
            prim.GetAttribute("stbtools:label").Get(),
            camera_from_world @ world_from_object,
        )
    attrs = {name: float(cam.GetPrim().GetAttribute(name).Get()) for name in camera_apertures(Camera(1, 1, 1, 1, 0, 0))}
    return world_from_camera, berries, attrs


@dataclass(frozen=True, eq=False)
class StagePart:
    """One mesh of a stage: ``kind`` (berry, calyx, stem, leaf, background), the berry it belongs to
    (its instance id; 0 for none), and the mesh in the OpenCV camera frame, metres."""

    kind: str
    berry: int
    mesh: Mesh


def read_stage_parts(path: str | Path) -> tuple[list[StagePart], np.ndarray | None, tuple[Support, ...]]:
    """Every mesh of a stage written by :func:`write_stage`, in the camera frame, with the arm's
    ``camera_to_base`` (None when the stage places no arm) and its supports; a stage missing its
    camera, its geometry sublayer or a mesh's points is an :class:`InputError` naming it."""
    require("pxr", "usd")
    from pxr import Usd, UsdGeom

    path = Path(path)
    if not path.is_file():
        raise InputError("no such file", path)
    try:
        stage = Usd.Stage.Open(str(path))
    except Exception as exc:  # noqa: BLE001 - pxr raises its own Tf errors for broken layers
        raise InputError(f"not a readable USD stage: {' '.join(str(exc).split())[:200]}", path) from None
    time = Usd.TimeCode.Default()
    cam = stage.GetPrimAtPath("/World/Camera")
    if not cam.IsValid():
        raise InputError("the stage has no /World/Camera", path)
    world_from_camera = np.array(UsdGeom.Camera(cam).ComputeLocalToWorldTransform(time)).T @ OPENCV_TO_USD_CAMERA
    camera_from_world = np.linalg.inv(world_from_camera)
    parts = []
    for scope, kind_of in (("/World/Berries", None), ("/World/Plant", "stbtools:kind")):
        for prim in stage.GetPrimAtPath(scope).GetChildren():
            shape = UsdGeom.Mesh(prim)
            points, faces = shape.GetPointsAttr().Get(), shape.GetFaceVertexIndicesAttr().Get()
            if points is None or faces is None or not len(points):
                raise InputError(
                    f"{prim.GetPath()} has no points or faces (is its .geometry.usdc sublayer beside it?)", path
                )
            world = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(time)).T
            mesh = Mesh(np.asarray(points, np.float64), np.asarray(faces, np.int64)).transformed(
                camera_from_world @ world
            )
            if kind_of is None:
                parts.append(StagePart("berry", int(prim.GetAttribute("stbtools:instanceId").Get()), mesh))
            else:
                owner = prim.GetAttribute("stbtools:berry")
                parts.append(StagePart(str(prim.GetAttribute(kind_of).Get()), int(owner.Get()) if owner else 0, mesh))
    robot = stage.GetPrimAtPath("/World/Robot")
    if not robot.IsValid():
        return parts, None, ()
    world_from_base = np.array(UsdGeom.Xformable(robot).ComputeLocalToWorldTransform(time)).T
    supports = []
    for prim in stage.GetPrimAtPath("/World/Robot/Supports").GetChildren():
        normal = np.array(UsdGeom.Xformable(prim).GetLocalTransformation(time)).T[:3, 2]
        name, offset = prim.GetAttribute("stbtools:support").Get(), prim.GetAttribute("stbtools:offset").Get()
        supports.append(Support(str(name), tuple(float(v) for v in normal), float(offset)))  # type: ignore[arg-type]
    return parts, np.linalg.inv(world_from_base) @ world_from_camera, tuple(supports)
