"""Further registered views of a sampled scene: where a wrist camera on the Z1 would look from.

View 0 is the scene's own camera. View j >= 1 turns that camera about the vertical through the
plant centre (world z through the origin), alternately to either side and by ``step_deg`` more
every second view (+30, -30, +60, -60 degrees, ...), so that each looks at the truss from the same
distance but another side. A view is kept only where the arm can carry the camera there: its
centre within ``WRIST_CAMERA_REACH_M`` of the shoulder and above the base plane; a turn that is
out of reach is shortened (by a quarter at a time, down to ``MIN_TURN_DEG``) until it is not.

Every view renders the same meshes through the same sensor model; its frame carries its own
``camera_to_base``, so that all views share the arm's base frame.
"""

from __future__ import annotations

import numpy as np

from stbtools.errors import ConfigError
from stbtools.synth.render import Render, render
from stbtools.synth.scene import SceneObject, SynthBerry, SynthScene
from stbtools.synth.sensor import SensorConfig, simulate_depth
from stbtools.types import Frame

# The Z1's shoulder (joint2) above its base, metres (design section 6: 0.0585 + 0.045).
SHOULDER_M = np.array([0.0, 0.0, 0.1035])
# How far from the shoulder the wrist camera can be carried, metres: the arm reaches about 0.745 m
# to the jaw pivot; a camera on the wrist sits ~0.1 m before it, and a margin leaves it a choice of
# orientations there.
WRIST_CAMERA_REACH_M = 0.6
# Lowest the camera may go above the base plane, metres (the wrist motors' radius and a margin).
MIN_HEIGHT_M = 0.05
MIN_TURN_DEG = 5.0


def view_frame_id(frame_id: str, view: int) -> str:
    """The frame id of view ``view`` of scene ``frame_id``: the scene's own id for view 0."""
    return frame_id if view == 0 else f"{frame_id}_v{view}"


def _turn_z(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    out = np.eye(4)
    out[:2, :2] = [[c, -s], [s, c]]
    return out


def reachable_camera(camera_to_base: np.ndarray) -> bool:
    """Can the wrist camera be carried to a pose with this (4, 4) ``camera_to_base``?"""
    centre = camera_to_base[:3, 3]
    return bool(np.linalg.norm(centre - SHOULDER_M) <= WRIST_CAMERA_REACH_M and centre[2] >= MIN_HEIGHT_M)


def view_poses(scene: SynthScene, count: int, step_deg: float = 30.0) -> list[np.ndarray]:
    """(4, 4) world-from-camera of each of ``count`` views (module docstring), view 0 first.

    Raises
    ------
    ConfigError : the scene places no arm, or a view is out of the wrist camera's reach even at
        the smallest turn.
    """
    if scene.camera_to_base is None:
        raise ConfigError("views need the arm's mount (camera_to_base) to keep them within its reach")
    base_from_world = scene.camera_to_base @ np.linalg.inv(scene.world_from_camera)
    poses = [scene.world_from_camera]
    for view in range(1, count):
        turn = np.radians(step_deg * ((view + 1) // 2) * (1 if view % 2 else -1))
        while True:
            pose = _turn_z(turn) @ scene.world_from_camera
            if reachable_camera(base_from_world @ pose):
                break
            turn *= 0.75
            if abs(np.degrees(turn)) < MIN_TURN_DEG:
                raise ConfigError(f"view {view} is out of the wrist camera's reach at every turn")
        poses.append(pose)
    return poses


def seen_from(scene: SynthScene, world_from_camera: np.ndarray) -> SynthScene:
    """The same scene seen by a camera at ``world_from_camera``: every mesh and berry pose moved into
    that camera's frame, and its ``camera_to_base``."""
    moved = np.linalg.inv(world_from_camera) @ scene.world_from_camera  # old camera -> new camera
    camera_to_base = None if scene.camera_to_base is None else scene.camera_to_base @ np.linalg.inv(moved)
    berries = [SynthBerry(b.id, b.label, b.colour, b.template, moved @ b.pose, b.shape) for b in scene.berries]
    objects = [SceneObject(o.kind, o.mesh.transformed(moved), o.berry, o.material) for o in scene.objects]
    return SynthScene(scene.camera, world_from_camera, berries, objects, camera_to_base, scene.supports)


def render_views(
    frame_id: str, scene: SynthScene, count: int, seed: int, sensor: SensorConfig
) -> list[tuple[SynthScene, Render, Frame]]:
    """Views 1 .. ``count`` - 1 of ``scene`` (view 0 is the scene's own render), each rendered and
    sensed with its own seeded generator (view 0's bytes do not change with ``count``)."""
    out = []
    for view, pose in enumerate(view_poses(scene, count)[1:], 1):
        rng = np.random.default_rng([seed, 3, view])
        seen = seen_from(scene, pose)
        ideal = render(seen, rng)
        depth = simulate_depth(ideal.depth_m, seen.camera, rng, sensor, incidence_cos=ideal.cosine)
        out.append((seen, ideal, Frame(view_frame_id(frame_id, view), ideal.rgb, depth, seen.camera)))
    return out
