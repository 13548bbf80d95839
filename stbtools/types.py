"""The data passed between stages: plain numpy arrays in small frozen dataclasses.

Units are metres and radians. Images are row-major (height, width); colour is RGB order (OpenCV's
BGR stays inside the I/O functions). The camera frame is OpenCV's: x right, y down, z forward.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np

from stbtools.errors import InputError
from stbtools.geometry import fibonacci_directions, transform_points

Ripeness = Literal["ripe", "unripe"]
RIPENESS: tuple[Ripeness, ...] = ("ripe", "unripe")  # ``x in RIPENESS`` narrows x to Ripeness


def as_ripeness(kind: str) -> Ripeness:
    """``kind`` (an ellipsoid's, which may also be 'leaf') as a ripeness, else an InputError."""
    if kind not in RIPENESS:
        raise InputError(f"{kind!r} is not a ripeness (ripe or unripe)")
    return kind


@dataclass(frozen=True)
class Camera:
    """Intrinsics of a depth-aligned colour camera: pinhole, with Brown-Conrady ``distortion``
    (k1 k2 p1 p2 [k3 [k4 k5 k6]], OpenCV's order) when it has any, which :meth:`project` and
    :meth:`backproject` apply through OpenCV (``io.frames.check_camera`` refuses other models).

    ``depth_scale`` is in depth units per metre: 1000 for RealSense uint16 depth (1 mm units),
    5000 for TUM. Float depth images are metres and ignore it.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    depth_scale: float = 1000.0
    model: str = "pinhole"
    distortion: tuple[float, ...] = ()

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, points: np.ndarray) -> np.ndarray:
        """(n, 2) float64 pixel coordinates (column u, row v) of (n, 3) camera-frame points, metres
        (z > 0; pixel centres at whole numbers)."""
        points = np.asarray(points, np.float64).reshape(-1, 3)
        if any(self.distortion):
            import cv2

            zero = np.zeros(3)
            return cv2.projectPoints(points, zero, zero, self.K, np.asarray(self.distortion))[0].reshape(-1, 2)
        return np.column_stack(
            [self.fx * points[:, 0] / points[:, 2] + self.cx, self.fy * points[:, 1] / points[:, 2] + self.cy]
        )

    def backproject(self, depth_m: np.ndarray, pixels: np.ndarray | None = None) -> np.ndarray:
        """(n, 3) float64 camera-frame points, metres, of the row-major ``pixels`` (default: every
        pixel with depth) of a (height, width) depth image in metres."""
        pixels = np.flatnonzero(depth_m > 0) if pixels is None else np.asarray(pixels)
        z = np.asarray(depth_m).ravel()[pixels].astype(np.float64)
        v, u = np.divmod(pixels, self.width)
        if any(self.distortion):  # the rays of the pixels, undistorted
            import cv2

            seen = np.column_stack([u, v]).astype(np.float64).reshape(-1, 1, 2)
            stop = (
                cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS,
                100,
                1e-10,
            )  # OpenCV's default 5 steps miss by a pixel
            rays = cv2.undistortPoints(seen, self.K, np.asarray(self.distortion), None, None, None, stop).reshape(-1, 2)
            return np.column_stack([rays * z[:, None], z])
        return np.stack([(u - self.cx) * (z / self.fx), (v - self.cy) * (z / self.fy), z], axis=1)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["distortion"] = list(self.distortion)
        return d


@dataclass(frozen=True, eq=False)
class Frame:
    """One RGB-D frame: ``rgb`` (h, w, 3) uint8, ``depth`` (h, w) uint16 in camera units or
    float32 metres, aligned to the colour image. 0 or NaN depth means no measurement."""

    id: str
    rgb: np.ndarray
    depth: np.ndarray
    camera: Camera

    def depth_m(self) -> np.ndarray:
        """(h, w) float32 depth in metres, 0 where there is no measurement."""
        return depth_to_metres(self.depth, self.camera.depth_scale)


def depth_to_metres(depth: np.ndarray, depth_scale: float) -> np.ndarray:
    """Depth image in metres (float32, 0 = no measurement) from uint16 units or float metres."""
    if depth.dtype == np.uint16:
        return depth.astype(np.float32) * np.float32(1.0 / depth_scale)
    out = np.asarray(depth, dtype=np.float32).copy()
    out[~np.isfinite(out)] = 0.0
    return out


@dataclass(frozen=True, eq=False)
class Cloud:
    """A point cloud: ``points`` (n, 3) float64 metres; optional ``colors`` (n, 3) uint8 RGB,
    ``normals`` (n, 3) float64 unit vectors, and ``sigma_mm`` (n,) float64, each point's
    uncertainty (a completion's calibrated standard deviation, millimetres)."""

    points: np.ndarray
    colors: np.ndarray | None = None
    normals: np.ndarray | None = None
    sigma_mm: np.ndarray | None = None

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=np.float64).reshape(-1, 3)
        object.__setattr__(self, "points", pts)
        for name, dtype, width in (("colors", np.uint8, 3), ("normals", np.float64, 3), ("sigma_mm", np.float64, 1)):
            value = getattr(self, name)
            if value is not None:
                value = np.asarray(value, dtype=dtype).reshape((-1, 3) if width == 3 else (-1,))
                if len(value) != len(pts):
                    raise ValueError(f"{name} has {len(value)} rows for {len(pts)} points")
                object.__setattr__(self, name, value)

    def __len__(self) -> int:
        return len(self.points)

    def select(self, index: np.ndarray) -> Cloud:
        """The cloud restricted to ``index`` (boolean mask or integer indices)."""
        colors = None if self.colors is None else self.colors[index]
        normals = None if self.normals is None else self.normals[index]
        sigma = None if self.sigma_mm is None else self.sigma_mm[index]
        return Cloud(self.points[index], colors, normals, sigma)


@dataclass(frozen=True, eq=False)
class Instance:
    """One segmented berry: a (h, w) bool ``mask`` (None for a berry found in a cloud without an
    image), its ripeness, detector ``score`` in [0, 1], the detector's ``class_name``, and once
    extracted, its points."""

    id: int
    label: Ripeness
    score: float
    mask: np.ndarray | None
    class_name: str = ""
    cloud: Cloud | None = None


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh: ``vertices`` (n, 3) float64 metres, ``faces`` (m, 3) int64 vertex indices,
    counter-clockwise seen from outside."""

    vertices: np.ndarray
    faces: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "vertices", np.asarray(self.vertices, np.float64).reshape(-1, 3))
        object.__setattr__(self, "faces", np.asarray(self.faces, np.int64).reshape(-1, 3))

    def transformed(self, matrix: np.ndarray) -> Mesh:
        """The mesh moved by a (4, 4) rigid transform."""
        return Mesh(transform_points(matrix, self.vertices), self.faces)

    def extent_m(self) -> np.ndarray:
        """(3,) bounding-box size, metres."""
        return np.ptp(self.vertices, axis=0) if len(self.vertices) else np.zeros(3)


@dataclass(frozen=True, eq=False)
class Ellipsoid:
    """``centre_m`` (3,) and ``semi_axes_m`` (3,) in metres, ``rotation`` (3, 3) object-to-camera;
    ``kind`` is 'ripe', 'unripe' or 'leaf'."""

    centre_m: np.ndarray
    semi_axes_m: np.ndarray
    rotation: np.ndarray
    kind: str

    def surface_points(self, count: int = 20000) -> np.ndarray:
        """(count, 3) points spread evenly in angle over the surface (a Fibonacci sphere, stretched)."""
        return (fibonacci_directions(count) * self.semi_axes_m) @ self.rotation.T + self.centre_m

    def surface_distance(self, points: np.ndarray) -> np.ndarray:
        """(n,) approximate distance of (n, 3) points to the surface, metres (dense-sample KD-tree;
        error below 0.5 mm for berry-sized ellipsoids)."""
        from scipy.spatial import cKDTree  # scipy's import is slow: types.py is loaded by every command

        return cKDTree(self.surface_points(80000)).query(points)[0]


@dataclass(frozen=True)
class Support:
    """A solid half-space the arm must not enter: points x (base frame) with ``normal`` . x <
    ``offset`` are inside; ``normal`` (3,) is a unit vector pointing out of the solid (up)."""

    name: str
    normal: tuple[float, float, float]
    offset: float

    def depth(self, points: np.ndarray) -> np.ndarray:
        """(n,) how far each of (n, 3) base-frame points lies inside the solid, metres (<= 0: outside)."""
        return self.offset - np.asarray(points, np.float64) @ np.asarray(self.normal)
