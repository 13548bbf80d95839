"""The frames folder: the on-disk form of RGB-D frames that every stage reads.

Layout::

    FRAMES/camera.json        width, height, fx, fy, cx, cy, depth_scale [, model, distortion]
    FRAMES/rgb/<id>.png       colour (PNG or JPEG)
    FRAMES/depth/<id>.png     uint16 depth in 1/depth_scale metres (or <id>.npy, float32 metres)
    FRAMES/masks/...          optional detector masks (see stbtools.io.masks)
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from stbtools.errors import InputError
from stbtools.io.atomic import atomic_write, read_json, write_json
from stbtools.io.clouds import read_npy
from stbtools.io.images import read_image, write_png
from stbtools.types import Camera, Frame

CAMERA_FILE = "camera.json"
RGB_SUFFIXES = (".png", ".jpg", ".jpeg")
# Float depth above this many metres is almost surely millimetres saved as float.
MAX_PLAUSIBLE_DEPTH_M = 50.0


def read_camera(path: str | Path) -> Camera:
    """Read and validate ``camera.json``."""
    path = Path(path)
    if not path.parent.is_dir():
        raise InputError("not a frames folder (no such directory)", path.parent)
    if not path.exists():
        raise InputError("missing camera intrinsics file", path)
    return parse_camera(read_json(path), path)


# Larger images are no camera's; the bound keeps a corrupt size from allocating terabytes.
MAX_IMAGE_SIDE_PX = 20000


# Distortion models that OpenCV's point undistortion takes (k1 k2 p1 p2 [k3 [k4 k5 k6]]):
# Brown-Conrady, under the names sources give it (a ROS camera_info without a model is plumb_bob).
BROWN_CONRADY = frozenset({"pinhole", "plumb_bob", "brown_conrady", "radtan", "rational_polynomial", "opencv"})


def parse_camera(data: object, path: str | Path | None = None) -> Camera:
    """A :class:`Camera` from its JSON form (``width, height, fx, fy, cx, cy`` and optional
    ``depth_scale``, ``model``, ``distortion``), every value checked: sizes whole and positive, focal
    lengths and the depth scale positive, everything finite. :class:`InputError` naming ``path``."""
    if not isinstance(data, dict):
        raise InputError("expected a JSON object with width, height, fx, fy, cx, cy", path)
    missing = [k for k in ("width", "height", "fx", "fy", "cx", "cy") if k not in data]
    if missing:
        raise InputError(f"missing intrinsics: {', '.join(missing)}", path)
    if not isinstance(data.get("model", "pinhole"), str):
        raise InputError(f"the camera model must be a name, got {data['model']!r}"[:200], path)
    try:
        distortion = data.get("distortion", ())
        if not isinstance(distortion, (list, tuple)):
            raise ValueError(f"distortion must be a list, got {distortion!r}")
        camera = Camera(
            width=_int(data["width"]),
            height=_int(data["height"]),
            fx=_float(data["fx"]),
            fy=_float(data["fy"]),
            cx=_float(data["cx"]),
            cy=_float(data["cy"]),
            depth_scale=_float(data.get("depth_scale", 1000.0)),
            model=str(data.get("model", "pinhole")),
            distortion=tuple(_float(d) for d in distortion),
        )
    except (TypeError, ValueError, OverflowError) as exc:
        raise InputError(f"intrinsics must be numbers: {exc}", path) from None
    return check_camera(camera, path)


def check_camera(camera: Camera, path: str | Path | None = None) -> Camera:
    """``camera`` if its intrinsics are plausible (sizes 1 to 20000 pixels; focal lengths and depth
    scale positive; everything finite; distortion only of the Brown-Conrady models, which
    :class:`~stbtools.types.Camera` projects and back-projects through OpenCV), else
    :class:`InputError` naming the value and ``path``. Every capture source checks its camera
    before any frame is written."""
    for name in ("fx", "fy", "cx", "cy", "depth_scale", *(() if not camera.distortion else ("distortion",))):
        values = np.atleast_1d(getattr(camera, name))
        if not np.isfinite(values).all() or np.abs(values).max(initial=0) > 1e9:
            raise InputError(f"{name} must be a finite number of sensible size, got {getattr(camera, name)}", path)
    for name in ("width", "height"):
        if not 0 < getattr(camera, name) <= MAX_IMAGE_SIDE_PX:
            raise InputError(f"{name} must be 1 to {MAX_IMAGE_SIDE_PX} pixels, got {getattr(camera, name)}", path)
    for name in ("fx", "fy", "depth_scale"):
        if getattr(camera, name) <= 0:
            raise InputError(f"{name} must be positive, got {getattr(camera, name)}", path)
    if any(camera.distortion) and (
        camera.model.lower() not in BROWN_CONRADY or len(camera.distortion) not in (4, 5, 8)
    ):
        raise InputError(
            f"camera model {camera.model!r} with {len(camera.distortion)} distortion coefficients is not modelled"
            " (pinhole, or Brown-Conrady with 4, 5 or 8: plumb_bob, brown_conrady, rational_polynomial); undistort"
            " the images first",
            path,
        )
    return camera


def _float(value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{value!r} is not a number")
    return float(value)


def _int(value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not float(value).is_integer():
        raise ValueError(f"{value!r} is not a whole number")
    return int(value)


def write_camera(path: str | Path, camera: Camera) -> None:
    write_json(path, camera.to_dict())


def list_frames(folder: str | Path) -> list[str]:
    """Sorted frame ids (file stems) of the colour images of a frames folder."""
    folder = Path(folder)
    rgb_dir = folder / "rgb"
    if not folder.is_dir():
        raise InputError("not a frames folder (no such directory)", folder)
    try:
        ids = sorted(p.stem for p in rgb_dir.iterdir() if p.suffix.lower() in RGB_SUFFIXES)
    except OSError as exc:
        raise InputError(f"cannot list colour images: {exc.strerror or exc}", rgb_dir) from None
    if not ids:
        raise InputError("no colour images (expected rgb/<frame>.png)", rgb_dir)
    return ids


def frame_paths(folder: Path, frame_id: str) -> tuple[Path, list[Path]]:
    """The colour file of a frame and every depth file there is for it (a link counts, even one that
    leads nowhere: it fails as that frame's input). Where there is none, the name it should have."""
    rgb = next((p for s in RGB_SUFFIXES if os.path.lexists(p := folder / "rgb" / f"{frame_id}{s}")), None)
    depths = [p for s in (".png", ".npy") if os.path.lexists(p := folder / "depth" / f"{frame_id}{s}")]
    return rgb or folder / "rgb" / f"{frame_id}.png", depths or [folder / "depth" / f"{frame_id}.png"]


def frame_files(folder: str | Path, frame_id: str) -> tuple[Path, Path]:
    """The colour and depth files of one frame (where one is missing, the path it should have);
    :class:`InputError` when the frame has two depth files (.png and .npy): which one is meant?"""
    rgb, depths = frame_paths(Path(folder), frame_id)
    if len(depths) > 1:
        raise InputError(
            f"two depth files for frame {frame_id} ({depths[0].name} and {depths[1].name}); keep one", depths[1]
        )
    return rgb, depths[0]


def read_frame(folder: str | Path, frame_id: str, camera: Camera | None = None) -> Frame:
    """Read and validate one frame of a frames folder (``camera`` defaults to its camera.json)."""
    folder = Path(folder)
    camera = camera or read_camera(folder / CAMERA_FILE)
    rgb_path, depth_path = frame_files(folder, frame_id)
    if not os.path.lexists(rgb_path):
        raise InputError("missing colour image", rgb_path)
    if not os.path.lexists(depth_path):
        raise InputError("missing depth image", depth_path)
    # The headers' sizes are checked against camera.json before decoding: a huge image is never allocated.
    size = (camera.width, camera.height)
    rgb = read_image(rgb_path, color=True, size=size, sized_by=CAMERA_FILE)
    depth = read_depth(depth_path, size, CAMERA_FILE)
    if not np.any(depth > 0):  # NaN compares false, so all-NaN is caught too
        raise InputError("depth image has no valid measurement (all zero or NaN)", depth_path)
    return Frame(frame_id, rgb, depth, camera)


def read_depth(path: Path, size: tuple[int, int] | None = None, sized_by: str = "") -> np.ndarray:
    """A depth image (16-bit PNG or a ``.npy`` array), of ``size`` (width, height) when given (see
    :func:`~stbtools.io.images.read_image`)."""
    if path.suffix.lower() == ".npy":
        depth = read_npy(path)
        if size is not None and depth.shape != tuple(size)[::-1]:
            shown = "x".join(map(str, depth.shape[::-1]))
            raise InputError(f"depth is {shown} but {sized_by or 'its camera'} says {size[0]}x{size[1]}", path)
        if depth.ndim != 2 or depth.dtype.kind not in "fu":
            raise InputError(f"expected a (h, w) float depth array, got {depth.dtype} {depth.shape}", path)
        if depth.dtype == np.uint16:
            return depth
        return check_float_depth(depth.astype(np.float32), path)
    depth = read_image(path, color=False, size=size, sized_by=sized_by)
    if depth.dtype != np.uint16:
        raise InputError(f"depth PNG must be 16-bit, got {depth.dtype.itemsize * 8}-bit", path)
    return depth


def check_float_depth(depth: np.ndarray, path: Path | None = None) -> np.ndarray:
    """Validate float depth in metres: NaN/inf are holes; negatives and millimetre-sized values fail."""
    finite = depth[np.isfinite(depth)]
    if finite.size and finite.min() < 0:
        raise InputError(f"float depth has negative values (min {finite.min():.3f})", path)
    if finite.size and finite.max() > MAX_PLAUSIBLE_DEPTH_M:
        raise InputError(
            f"float depth reaches {finite.max():.0f}; float depth must be metres (is it millimetres?)",
            path,
        )
    return depth


def write_frame(folder: str | Path, frame: Frame) -> None:
    """Write one frame (colour PNG, depth as uint16 PNG or float32 .npy) into a frames folder.
    Depth goes first: frames are listed by their colour images, so a run killed between the two
    writes leaves no frame without depth."""
    folder = Path(folder)
    if frame.depth.dtype == np.uint16:
        write_png(folder / "depth" / f"{frame.id}.png", frame.depth)
    else:
        with atomic_write(folder / "depth" / f"{frame.id}.npy") as handle:
            np.save(handle, frame.depth.astype(np.float32))
    write_png(folder / "rgb" / f"{frame.id}.png", frame.rgb)
