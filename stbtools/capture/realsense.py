"""Intel RealSense recordings (``.db3``, written by librealsense 2.57 and later, and legacy
``.bag``), played back through pyrealsense2 with no camera attached: no looping, not in real time
(playback waits for the converter, so no frame is dropped).

Intrinsics are the colour stream's, and the depth scale is the recording's depth units (1000 per
metre for 1 mm). Depth is aligned to colour with ``rs.align``, unless the recording's depth is
already registered (same size and intrinsics, identity extrinsics), in which case it is kept
bit for bit (alignment would resample it).
"""

from __future__ import annotations

import queue
import sqlite3
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from stbtools.capture import CaptureConfig, CapturedFrame, Item, Source
from stbtools.errors import InputError
from stbtools.geometry import check_rotation
from stbtools.optional import require
from stbtools.types import Camera

SUFFIXES = (".bag", ".db3")
# After playback stops, the sensors' callbacks may still hold frames: wait this long for them.
_DRAIN_S = 0.5
# Frames (of both streams) the player may run ahead of the converter before it is paused.
_AHEAD = 16


def recording_topics(path: Path) -> list[str] | None:
    """Topic names of a ``.db3`` (ROS 2 SQLite) or ``.bag`` (ROS 1) file; None if unreadable."""
    try:
        if path.suffix.lower() == ".db3":
            with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as db:
                return [row[0] for row in db.execute("SELECT name FROM topics")]
        from rosbags.rosbag1 import Reader

        with Reader(path) as reader:
            return [c.topic for c in reader.connections]
    except Exception:  # noqa: BLE001 - any failure to list means "not readable as a bag"; playback reports the cause
        return None


def colour_messages(path: Path) -> int | None:
    """Colour frames a ``.db3`` recording holds (None for ``.bag`` or if unreadable)."""
    if path.suffix.lower() != ".db3":
        return None
    try:
        with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as db:
            query = (
                "SELECT COUNT(*) FROM messages JOIN topics ON topics.id = messages.topic_id "
                "WHERE topics.name LIKE '/device_%/sensor_%/Color_%/image/data%'"
            )
            return db.execute(query).fetchone()[0] or None
    except sqlite3.Error:
        return None


def is_recording(path: Path) -> bool:
    """librealsense writes ``/file_version`` and ``/device_0/...`` topics; an unreadable file of
    these suffixes is taken as a recording, so that playback names what is wrong with it."""
    if not path.is_file() or path.suffix.lower() not in SUFFIXES:
        return False
    topics = recording_topics(path)
    return topics is None or any(t == "/file_version" or t.startswith("/device_0/") for t in topics)


def detect(path: Path) -> str | None:
    return f"an Intel RealSense recording ({path.suffix.lower()})" if is_recording(path) else None


def open_source(path: Path, config: CaptureConfig) -> Source:
    rs = require("pyrealsense2", "realsense")
    if not path.is_file():
        raise InputError("a RealSense recording must be a .bag or .db3 file", path)
    _probe(path)
    try:
        device = rs.context().load_device(str(path))
    except RuntimeError as exc:
        raise InputError(f"cannot play the recording: {exc}", path) from None
    playback = device.as_playback()
    # Set before any sensor starts: rs.pipeline starts playing in real time first, and drops
    # the first frames of a recording now and then (measured: 1 or 2 of 40 in 3 of 10 runs).
    playback.set_real_time(False)
    profiles: dict[Any, tuple[Any, Any]] = {}  # stream type -> (sensor, video stream profile)
    for sensor in device.query_sensors():
        for profile in sensor.get_stream_profiles():
            if profile.is_video_stream_profile() and profile.stream_type() in (rs.stream.color, rs.stream.depth):
                profiles.setdefault(profile.stream_type(), (sensor, profile.as_video_stream_profile()))
    missing = [name for name, kind in (("colour", rs.stream.color), ("depth", rs.stream.depth)) if kind not in profiles]
    if missing:
        raise InputError(f"the recording has no {' and no '.join(missing)} stream", path)
    (colour_sensor, colour), (depth_sensor, depth) = profiles[rs.stream.color], profiles[rs.stream.depth]
    units = depth_sensor.as_depth_sensor().get_depth_scale()
    camera = _camera(colour.get_intrinsics(), units)
    aligner = None if _registered(colour, depth) else _Aligner(depth, colour, units, path)
    notes = [
        f"colour {camera.width}x{camera.height} {str(colour.format()).split('.')[-1]}, depth "
        f"{depth.width()}x{depth.height()}, depth units {_shortest(units):g} m",
        "depth already registered to colour: kept as recorded" if aligner is None else "depth aligned to colour",
    ]
    recorded = colour_messages(path)
    count = recorded or max(1, round(playback.get_duration().total_seconds() * (colour.fps() or 30)))
    player = _Player(rs, playback, [(colour_sensor, colour), (depth_sensor, depth)])
    items = _pairs(rs, player, aligner, config.pair_tolerance_s, path, recorded)
    return Source("realsense", path, camera, items, detect(path) or "", count, notes, player.stop)


# librealsense hangs, deaf to signals, on some malformed recordings (topics that look right around
# messages that are not): each recording is opened first in a child process that can be killed.
PROBE_TIMEOUT_S = 30
_PROBE = "import sys, pyrealsense2 as rs; [s.get_stream_profiles() for s in rs.context().load_device(sys.argv[1]).query_sensors()]"


def _probe(path: Path) -> None:
    """:class:`InputError` when librealsense cannot open ``path`` within ``PROBE_TIMEOUT_S``."""
    try:
        result = subprocess.run([sys.executable, "-c", _PROBE, str(path)], capture_output=True, text=True,
                                timeout=PROBE_TIMEOUT_S)  # fmt: skip
    except subprocess.TimeoutExpired:
        raise InputError(f"librealsense did not open the recording within {PROBE_TIMEOUT_S} s (a malformed recording?)",
                         path) from None  # fmt: skip
    if result.returncode != 0:
        last = (result.stderr.strip().splitlines() or ["librealsense failed"])[-1]
        raise InputError(f"cannot play the recording: {last.removeprefix('RuntimeError: ')}", path)


class _Player:
    """Plays the recording into a queue from librealsense's callbacks. A callback must return
    at once (a blocked one makes librealsense drop frames, measured), so the queue is unbounded and
    playback is paused while the converter is more than ``_AHEAD`` frames behind."""

    def __init__(self, rs, playback, streams):
        self.frames: queue.Queue = queue.Queue()
        self.playback = playback
        self.paused = False
        self.finished = threading.Event()
        self.sensors: list[Any] = []

        def on_status(status) -> None:
            if status == rs.playback_status.stopped:
                self.finished.set()

        playback.set_status_changed_callback(on_status)
        for sensor, _ in streams:
            if sensor not in self.sensors:
                sensor.open([p for s, p in streams if s == sensor])
                self.sensors.append(sensor)
        # Playback begins when the first sensor starts: paused, the others' first frames are not lost.
        playback.pause()
        for sensor in self.sensors:
            sensor.start(self._receive)
        playback.resume()

    def _receive(self, frame) -> None:
        # Copy now: the buffer goes back to librealsense when the callback returns.
        self.frames.put(
            (
                frame.get_profile().stream_type(),
                frame.get_timestamp() / 1000.0,
                frame.get_frame_number(),
                np.asanyarray(frame.get_data()).copy(),
                frame.get_profile().format(),
            )
        )

    def __iter__(self):
        while True:
            backlog = self.frames.qsize()
            if backlog > _AHEAD and not self.paused:
                self.playback.pause()
                self.paused = True
            elif backlog < _AHEAD // 2 and self.paused:
                self.playback.resume()
                self.paused = False
            try:
                yield self.frames.get(timeout=_DRAIN_S)
            except queue.Empty:
                if self.finished.is_set():
                    return  # stopped, and the callbacks have delivered what they held

    def stop(self) -> None:
        for sensor in self.sensors:
            sensor.stop()
            sensor.close()
        self.sensors = []


def _pairs(rs, player: _Player, aligner, tolerance_s: float, path: Path, recorded: int | None) -> Iterator[Item]:
    """Pair each colour frame with the depth frame nearest in time (within the tolerance) as
    they arrive. The two streams come from separate threads, each in time order, so one may run
    ahead: a held frame is given up only once the other stream has passed it by the tolerance.

    librealsense stops playback at a message it cannot read and only logs it, so fewer colour
    frames than the file holds (``recorded``, None if unknown) mean a corrupt recording."""
    held: dict[bool, list] = {True: [], False: []}
    index = 0
    colour_frames = 0
    for kind, stamp, number, data, fmt in player:
        is_colour = kind == rs.stream.color
        colour_frames += is_colour
        held[not is_colour] = [f for f in held[not is_colour] if f[0] >= stamp - tolerance_s]
        match = min(held[not is_colour], key=lambda f: abs(f[0] - stamp), default=None)
        if match is None or abs(match[0] - stamp) > tolerance_s:
            held[is_colour].append((stamp, number, data, fmt))
            continue
        held[not is_colour].remove(match)
        colour, depth = ((stamp, number, data, fmt), match) if is_colour else (match, (stamp, number, data, fmt))
        rgb = _rgb(rs, colour[2], colour[3], path)
        z = depth[2] if aligner is None else aligner(depth[2])
        info = {"colour_frame_number": colour[1], "depth_frame_number": depth[1], "depth_timestamp_s": depth[0]}
        frame = CapturedFrame(rgb, z)
        yield Item(f"{index:06d}", colour[0], _loaded(frame), info)
        index += 1
    if recorded is not None and colour_frames < recorded:
        raise InputError(
            f"playback ended after {colour_frames} of the {recorded} colour frames recorded: "
            "librealsense could not read the rest (a corrupt recording)",
            path,
        )


def _loaded(frame: CapturedFrame) -> Callable[[], CapturedFrame]:
    """The loader of a frame decoded already (copied out of librealsense's buffers as it arrived)."""
    return lambda: frame


def _rgb(rs, data: np.ndarray, kind, path: Path) -> np.ndarray:
    conversions = {
        rs.format.rgb8: None,
        rs.format.bgr8: cv2.COLOR_BGR2RGB,
        rs.format.rgba8: cv2.COLOR_RGBA2RGB,
        rs.format.bgra8: cv2.COLOR_BGRA2RGB,
        rs.format.yuyv: cv2.COLOR_YUV2RGB_YUYV,
    }
    if kind not in conversions:
        raise InputError(f"colour format {kind} is not supported (rgb8, bgr8, rgba8, bgra8, yuyv are)", path)
    code = conversions[kind]
    return data if code is None else cv2.cvtColor(data, code)


def _shortest(value: float) -> float:
    """The decimal a float32 option was set from: 0.001 stored as float32 reads 0.0010000000475."""
    return float(str(np.float32(value)))


def _camera(intrinsics, depth_units_m: float) -> Camera:
    distortion = tuple(float(c) for c in intrinsics.coeffs)
    model = str(intrinsics.model).split(".")[-1]
    return Camera(
        intrinsics.width,
        intrinsics.height,
        intrinsics.fx,
        intrinsics.fy,
        intrinsics.ppx,
        intrinsics.ppy,
        1.0 / _shortest(depth_units_m),
        "pinhole" if not any(distortion) else model,
        distortion if any(distortion) else (),
    )


def _registered(colour, depth) -> bool:
    a, b = colour.get_intrinsics(), depth.get_intrinsics()
    same = (a.width, a.height, a.fx, a.fy, a.ppx, a.ppy) == (b.width, b.height, b.fx, b.fy, b.ppx, b.ppy)
    try:
        extrinsics = depth.get_extrinsics_to(colour)
    except RuntimeError:
        return False
    identity = np.allclose(np.reshape(extrinsics.rotation, (3, 3)), np.eye(3)) and not np.any(extrinsics.translation)
    return same and identity


class _Aligner:
    """Depth registered to the colour image as ``rs.align`` does: each depth pixel's footprint
    (its corners +-0.5 px) is projected into the colour image and filled with its depth value,
    the nearest winning. Pinhole projection (the recording's distortion is not applied)."""

    def __init__(self, depth, colour, depth_units_m: float, path: Path):
        self.d, self.c = depth.get_intrinsics(), colour.get_intrinsics()
        self.units = depth_units_m
        extrinsics = depth.get_extrinsics_to(colour)
        # librealsense stores the rotation column-major; a recording's may be anything at all.
        self.rotation = check_rotation(np.reshape(extrinsics.rotation, (3, 3)).T, "the depth-to-colour rotation", path)
        self.translation = np.asarray(extrinsics.translation, np.float64)  # metres
        if not np.isfinite(self.translation).all():
            raise InputError("the depth-to-colour translation holds NaN or infinite values", path)

    def __call__(self, depth: np.ndarray) -> np.ndarray:
        d, c = self.d, self.c
        v, u = np.nonzero(depth)
        values = depth[v, u]
        z = values * self.units
        corners = []
        for offset in (-0.5, 0.5):
            rays = np.stack([(u + offset - d.ppx) / d.fx, (v + offset - d.ppy) / d.fy, np.ones_like(z)])
            points = self.rotation @ (rays * z) + self.translation[:, None]
            corners.append(
                (
                    np.rint(points[0] / points[2] * c.fx + c.ppx).astype(np.int64),
                    np.rint(points[1] / points[2] * c.fy + c.ppy).astype(np.int64),
                )
            )
        (x0, y0), (x1, y1) = corners
        out = np.full(c.width * c.height, np.iinfo(np.uint16).max, np.uint16)
        for dy in range(int((y1 - y0).max(initial=0)) + 1):
            for dx in range(int((x1 - x0).max(initial=0)) + 1):
                x, y = x0 + dx, y0 + dy
                keep = (x <= x1) & (y <= y1) & (x >= 0) & (y >= 0) & (x < c.width) & (y < c.height)
                np.minimum.at(out, y[keep] * c.width + x[keep], values[keep])
        out[out == np.iinfo(np.uint16).max] = 0
        return out.reshape(c.height, c.width)
