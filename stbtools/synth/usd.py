"""USD export of a sampled scene (usd-core): one ``.usda`` stage per scene that Isaac Sim opens.

The stage is readable text (prims, poses, attributes, camera) whose sublayer
``<frame>.geometry.usdc`` holds the meshes' points and faces in USD's binary crate format: as
text they would be most of a scene's bytes and its slowest output.

Stage: metres (``metersPerUnit = 1``), z up, default prim ``/World``. Each berry is a mesh at
``/World/Berries/berry_<id>`` in its template coordinates with its pose as the transform, carrying
``stbtools:instanceId`` (the id of the instance masks) and ``stbtools:label`` (ripeness); the other parts
(calyces, stems, leaves, background) are meshes under ``/World/Plant`` in world coordinates; the
camera ``/World/Camera`` has the intrinsics of ``camera.json``: USD cameras look along -z with
+y up, so its transform is the OpenCV camera's with y and z flipped.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stbtools.geometry import transform_points
from stbtools.io.atomic import atomic_write, write_bytes
from stbtools.optional import require
from stbtools.synth.scene import ALBEDO, Scene
from stbtools.types import Camera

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


def write_stage(path: str | Path, scene: Scene, frame_id: str) -> None:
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
        if obj.berry:
            geom.GetPrim().CreateAttribute("stbtools:berry", Sdf.ValueTypeNames.Int).Set(obj.berry)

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
