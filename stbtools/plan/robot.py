"""The Unitree Z1 arm: kinematics and collision shapes from ``z1.urdf`` (loaded with pinocchio), a
parallel gripper made of boxes, and the camera-to-base transform.

Frames: the arm's base frame has z up and x forward (the URDF's ``link00``); clouds arrive in the
camera frame (OpenCV: x right, y down, z forward) and ``camera_to_base`` maps them into it. The
tool frame (TCP) sits between the jaws, half a finger length beyond the jaw pivot, with x the
approach direction, y the closing direction (the jaws move along it) and z = x cross y.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stbtools.data import data_path
from stbtools.geometry import check_rigid, transform_points
from stbtools.optional import require

URDF_PATH = data_path("z1.urdf")
JOINTS = ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6")
PIVOT_FRAME = "jaw_pivot"
# Openings whose finger placements a Z1 keeps (a plan sets a few hundred).
_FINGER_CACHE = 4096
PIVOT_X_M = 0.049  # jaw pivot beyond the mount

# Camera 0.30 m above the base, looking along the base's +x: camera x (right) = base -y,
# camera y (down) = base -z, camera z (forward) = base +x.
DEFAULT_CAMERA_TO_BASE = np.array(
    [
        [0.0, 0.0, 1.0, 0.0],
        [-1.0, 0.0, 0.0, 0.0],
        [0.0, -1.0, 0.0, 0.30],
        [0.0, 0.0, 0.0, 1.0],
    ]
)

# A ready pose: upper arm raised, forearm and gripper level and pointing forward.
READY_Q = (0.0, 1.0, -1.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Gripper:
    """A parallel gripper as three boxes: a palm from the mount to the jaw pivot, and two fingers
    beyond the pivot, ``opening_m`` apart (inner faces)."""

    opening_m: float = 0.06
    """Gap between the inner faces of the open jaws, metres."""
    finger_length_m: float = 0.05
    """Finger length beyond the jaw pivot, metres."""
    finger_thickness_m: float = 0.008
    """Finger size along the closing direction, metres."""
    finger_height_m: float = 0.02
    """Finger size across the closing direction (tool z), metres."""
    palm_width_m: float = 0.065
    """Palm size along the closing direction, metres (the wrist motor's diameter)."""
    palm_height_m: float = 0.05
    """Palm size along tool z, metres."""

    @property
    def tcp_x_m(self) -> float:
        """TCP offset from the jaw pivot along tool x: the middle of the fingers, metres."""
        return self.finger_length_m / 2

    def boxes(self) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """(name, size (3,), centre (3,)) of each box in the jaw-pivot frame, metres."""
        finger = np.array([self.finger_length_m, self.finger_thickness_m, self.finger_height_m])
        palm = ("palm", np.array([PIVOT_X_M, self.palm_width_m, self.palm_height_m]), np.array([-PIVOT_X_M / 2, 0, 0]))
        return [palm, *((name, finger, centre) for name, centre in self.finger_centres(self.opening_m))]

    def finger_centres(self, opening_m: float) -> list[tuple[str, np.ndarray]]:
        """(name, centre (3,)) of each finger box in the jaw-pivot frame opened to ``opening_m``, metres."""
        half_gap = opening_m / 2 + self.finger_thickness_m / 2
        return [
            ("finger_left", np.array([self.finger_length_m / 2, half_gap, 0.0])),
            ("finger_right", np.array([self.finger_length_m / 2, -half_gap, 0.0])),
        ]


class Chain:
    """The arm's serial chain as arrays, to move many configurations at once (numpy, batched): the
    same pinocchio model, read once (joint placements, revolute axes, the TCP frame's placement).

    Hundreds of IK starts in lock-step cost about what one start costs in a Python loop over
    pinocchio calls (which is where a plan's time went)."""

    def __init__(self, model, tcp_frame: int):
        self.lower, self.upper = model.lowerPositionLimit.copy(), model.upperPositionLimit.copy()
        self.offsets, self.rotations, self.axes = [], [], []
        for joint in range(1, model.njoints):
            if model.parents[joint] != joint - 1 or model.joints[joint].shortname()[-2:] not in ("RX", "RY", "RZ"):
                raise ValueError("Chain handles a serial chain of revolute joints about x, y or z")
            self.offsets.append(model.jointPlacements[joint].translation.copy())
            self.rotations.append(model.jointPlacements[joint].rotation.copy())
            self.axes.append("XYZ".index(model.joints[joint].shortname()[-1]))
        tcp = model.frames[tcp_frame]
        if tcp.parentJoint != model.njoints - 1:
            raise ValueError("the TCP frame must ride on the last joint")
        self.tcp_offset = tcp.placement.translation.copy()
        self.tcp_rotation = tcp.placement.rotation.copy()

    def forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """TCP rotations (n, 3, 3) and positions (n, 3) at (n, 6) joint values ``q``, with every
        joint's origin (n, 6, 3) and axis (n, 6, 3) in the base frame (for the Jacobian)."""
        q = np.asarray(q, np.float64)
        n = len(q)
        rotation = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
        position = np.zeros((n, 3))
        origins, axes = np.empty((n, len(self.axes), 3)), np.empty((n, len(self.axes), 3))
        for j, (offset, fixed, axis) in enumerate(zip(self.offsets, self.rotations, self.axes)):
            position = position + rotation @ offset
            rotation = rotation @ fixed
            origins[:, j], axes[:, j] = position, rotation[:, :, axis]
            # Rotating about the local axis mixes the other two columns.
            a, b = [(1, 2), (2, 0), (0, 1)][axis]
            c, s = np.cos(q[:, j])[:, None], np.sin(q[:, j])[:, None]
            col_a, col_b = rotation[:, :, a].copy(), rotation[:, :, b].copy()
            rotation[:, :, a] = c * col_a + s * col_b
            rotation[:, :, b] = c * col_b - s * col_a
        return rotation @ self.tcp_rotation, position + rotation @ self.tcp_offset, origins, axes

    def poses(self, q: np.ndarray) -> np.ndarray:
        """(n, 4, 4) TCP poses at (n, 6) joint values."""
        rotation, position, _, _ = self.forward(q)
        out = np.broadcast_to(np.eye(4), (len(rotation), 4, 4)).copy()
        out[:, :3, :3], out[:, :3, 3] = rotation, position
        return out


class Z1:
    """The Z1 arm with a gripper. ``q`` is always (6,) float radians, in ``JOINTS`` order.

    Parameters
    ----------
    gripper : the gripper's shape; its boxes are added to the URDF's collision cylinders.
    camera_to_base : (4, 4) transform mapping camera coordinates into the base frame.
    """

    def __init__(self, gripper: Gripper = Gripper(), camera_to_base: np.ndarray = DEFAULT_CAMERA_TO_BASE):
        pin = require("pinocchio", "plan")
        coal = require("coal", "plan")
        self.pin = pin
        self.gripper = gripper
        self.camera_to_base = check_rigid(camera_to_base, "camera_to_base")
        self.model = pin.buildModelFromUrdf(str(URDF_PATH))
        self.geometry = pin.buildGeomFromUrdf(self.model, str(URDF_PATH), pin.COLLISION)
        pivot = self.model.getFrameId(PIVOT_FRAME)
        frame = self.model.frames[pivot]
        for name, size, centre in gripper.boxes():
            placement = frame.placement * pin.SE3(np.eye(3), centre)
            self.geometry.addGeometryObject(
                pin.GeometryObject(name, frame.parentJoint, pivot, placement, coal.Box(*size))
            )
        tcp = pin.Frame(
            "tcp",
            frame.parentJoint,
            pivot,
            frame.placement * pin.SE3(np.eye(3), np.array([gripper.tcp_x_m, 0, 0])),
            pin.FrameType.OP_FRAME,
        )
        self.tcp_frame = self.model.addFrame(tcp)
        self.data = self.model.createData()
        self.geometry_data = self.geometry.createData()
        self.lower = self.model.lowerPositionLimit.copy()
        self.upper = self.model.upperPositionLimit.copy()
        self._low, self._high = self.lower - 1e-9, self.upper + 1e-9
        self.shape_names = [g.name for g in self.geometry.geometryObjects]
        self.shape_joints = np.array([g.parentJoint for g in self.geometry.geometryObjects])
        self.shapes = [g.geometry for g in self.geometry.geometryObjects]
        self.chain = Chain(self.model, self.tcp_frame)
        placement = frame.placement  # the jaw pivot relative to joint6
        self._pivot = (placement.rotation.copy(), placement.translation.copy())
        self._fingers: dict[float, dict[str, object]] = {}  # finger placements by opening, made once

    def finger_placements(self, opening_m: float) -> dict[str, object]:
        """Placements (pinocchio ``SE3``, relative to joint6) of the finger boxes opened to ``opening_m``
        (made once per opening: a plan sets the same candidates' openings in every tier; not to be
        modified)."""
        if opening_m not in self._fingers:
            if len(self._fingers) >= _FINGER_CACHE:
                self._fingers.clear()
            rotation, origin = self._pivot
            self._fingers[opening_m] = {
                name: self.pin.SE3(rotation, origin + rotation @ centre)
                for name, centre in self.gripper.finger_centres(opening_m)
            }
        return self._fingers[opening_m]

    def within_limits(self, q: np.ndarray) -> bool:
        return not bool(((q < self._low) | (q > self._high)).any())

    def tcp_pose(self, q: np.ndarray) -> np.ndarray:
        """(4, 4) TCP pose in the base frame at joint values ``q``."""
        self.pin.framesForwardKinematics(self.model, self.data, np.asarray(q, np.float64))
        return self.data.oMf[self.tcp_frame].homogeneous

    def frame_position(self, q: np.ndarray, frame: str) -> np.ndarray:
        """(3,) position of a URDF frame (a joint or link name) in the base frame, metres."""
        self.pin.framesForwardKinematics(self.model, self.data, np.asarray(q, np.float64))
        return self.data.oMf[self.model.getFrameId(frame)].translation.copy()

    def placements(self, q: np.ndarray) -> list:
        """coal ``Transform3s`` of every collision shape (``self.shapes`` order) at ``q``."""
        self.pin.updateGeometryPlacements(
            self.model, self.data, self.geometry, self.geometry_data, np.asarray(q, np.float64)
        )
        return self.geometry_data.oMg

    def to_base(self, points: np.ndarray) -> np.ndarray:
        """(n, 3) camera-frame points in the base frame."""
        return transform_points(self.camera_to_base, points)
