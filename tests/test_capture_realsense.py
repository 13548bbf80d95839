"""RealSense recordings: a .db3 recorded here with a pyrealsense2 software device (no camera) and
read back through playback, values exact."""

from __future__ import annotations

import json
import sqlite3
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from stbtools.capture import CaptureConfig, capture_folder, detect, open_source
from stbtools.cli.capture import app
from stbtools.io.frames import list_frames, read_camera, read_frame

rs = pytest.importorskip("pyrealsense2")

W, H = 64, 48


def intrinsics(width: int, height: int, fx: float, fy: float, cx: float, cy: float):
    intr = rs.intrinsics()
    intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = width, height, fx, fy, cx, cy
    intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
    return intr


def record(path: Path, frames: int = 5, depth_size: tuple[int, int] = (W, H), depth_value: int | None = None):
    """Record ``frames`` colour (rgb8) + depth (z16, 1 mm units) frames at 30 fps with a software
    device; returns the arrays. Colour intrinsics fx 50, fy 51, cx 31.5, cy 23.5; depth the same
    scaled to ``depth_size``; identity extrinsics."""
    device = rs.software_device()
    depth_sensor, colour_sensor = device.add_sensor("Depth"), device.add_sensor("Color")
    dw, dh = depth_size
    s = dw / W
    profiles = []
    for sensor, kind, uid, size, bpp, fmt, intr in (
        (
            depth_sensor,
            rs.stream.depth,
            0,
            depth_size,
            2,
            rs.format.z16,
            intrinsics(dw, dh, 50 * s, 51 * s, (31.5 + 0.5) * s - 0.5, (23.5 + 0.5) * s - 0.5),
        ),
        (colour_sensor, rs.stream.color, 1, (W, H), 3, rs.format.rgb8, intrinsics(W, H, 50.0, 51.0, 31.5, 23.5)),
    ):
        stream = rs.video_stream()
        stream.type, stream.index, stream.uid, stream.width, stream.height = kind, 0, uid, size[0], size[1]
        stream.fps, stream.bpp, stream.fmt, stream.intrinsics = 30, bpp, fmt, intr
        profiles.append(sensor.add_video_stream(stream))
    depth_sensor.add_read_only_option(rs.option.depth_units, 0.001)
    extrinsics = rs.extrinsics()
    extrinsics.rotation, extrinsics.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0, 0, 0]
    profiles[0].register_extrinsics_to(profiles[1], extrinsics)
    recorder = rs.recorder(str(path), device)
    queues = [rs.frame_queue(), rs.frame_queue()]
    for sensor, profile, queue in zip((depth_sensor, colour_sensor), profiles, queues):
        sensor.open(profile)
        sensor.start(queue)
    rng = np.random.default_rng(11)
    written = []
    for k in range(frames):
        depth = (
            rng.integers(300, 2000, (dh, dw), dtype=np.uint16)
            if depth_value is None
            else np.full((dh, dw), depth_value, np.uint16)
        )
        rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        for sensor, profile, image, bpp, width in (
            (depth_sensor, profiles[0], depth, 2, dw),
            (colour_sensor, profiles[1], rgb, 3, W),
        ):
            frame = rs.software_video_frame()
            frame.pixels, frame.stride, frame.bpp = image, width * bpp, bpp
            frame.timestamp, frame.domain, frame.frame_number = k * 1000 / 30, rs.timestamp_domain.hardware_clock, k
            frame.profile = profile.as_video_stream_profile()
            sensor.on_video_frame(frame)
        written.append((rgb, depth))
        time.sleep(0.02)  # the recorder writes from its own thread
    for sensor in (depth_sensor, colour_sensor):
        sensor.stop()
        sensor.close()
    del recorder  # closes the file
    return written


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("rs") / "capture.db3"
    return path, record(path)


def test_recorder_writes_a_ros2_sqlite_file(recording):
    path, _ = recording
    with sqlite3.connect(path) as db:
        topics = {name: kind for name, kind in db.execute("SELECT name, type FROM topics")}
    assert topics["/file_version"] == "std_msgs/msg/UInt32"
    assert topics["/device_0/sensor_0/Depth_0/image/data/compressedDepth"] == "sensor_msgs/msg/CompressedImage"
    assert detect(path) == ("realsense", "an Intel RealSense recording (.db3)")
    with pytest.raises(RuntimeError, match="must have .db3 extension"):
        rs.recorder(str(path.with_suffix(".bag")), rs.software_device())


def test_recording_round_trip_is_exact(recording, tmp_path):
    path, frames = recording
    source = open_source(path)
    camera = source.camera
    assert (camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy) == (W, H, 50.0, 51.0, 31.5, 23.5)
    assert camera.depth_scale == 1000.0
    assert "depth already registered to colour: kept as recorded" in source.notes
    outcomes = capture_folder(path, tmp_path / "out", CaptureConfig())
    assert [o.status for o in outcomes] == ["done"] * 5
    assert read_camera(tmp_path / "out" / "camera.json") == camera
    for k, (rgb, depth) in enumerate(frames):
        back = read_frame(tmp_path / "out", f"{k:06d}")
        np.testing.assert_array_equal(back.depth, depth)
        np.testing.assert_array_equal(back.rgb, rgb)
    index = json.loads((tmp_path / "out" / "frames.json").read_text())
    assert [round(f["timestamp_s"] * 30, 6) for f in index["frames"]] == [0, 1, 2, 3, 4]
    assert [f["colour_frame_number"] for f in index["frames"]] == [0, 1, 2, 3, 4]


def test_every_nth_and_limit(recording, tmp_path):
    path, _ = recording
    config = CaptureConfig(every_n=2, max_frames=2)
    capture_folder(path, tmp_path / "out", config)
    assert list_frames(tmp_path / "out") == ["000000", "000002"]


def test_depth_of_another_size_is_aligned_to_colour(tmp_path):
    path = tmp_path / "half.db3"
    record(path, frames=2, depth_size=(W // 2, H // 2), depth_value=800)
    source = open_source(path)
    assert "depth aligned to colour" in source.notes
    capture_folder(path, tmp_path / "out")
    depth = read_frame(tmp_path / "out", "000000").depth
    assert depth.shape == (H, W)
    # a plane at 0.8 m stays at 0.8 m wherever the aligned depth has a value
    assert set(np.unique(depth)) <= {0, 800} and (depth == 800).mean() > 0.9


def test_truncated_recording(recording, tmp_path):
    path, _ = recording
    broken = tmp_path / "cut.db3"
    broken.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    result = CliRunner().invoke(app, ["convert", str(broken), str(tmp_path / "out")])
    assert result.exit_code == 2
    lines = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert lines == [
        f"error: {broken}: cannot play the recording: Failed to open .db3 file '{broken}': Failed to "
        "setup storage. Error: Error when processing SQL statement. SQLite error (11): database "
        "disk image is malformed"
    ]


def test_corrupt_message_stops_with_the_frames_written_valid(tmp_path):
    path = tmp_path / "long.db3"
    record(path, frames=12)
    with sqlite3.connect(path) as db:  # garble the 7th colour image; the SQLite file stays valid
        (topic,) = db.execute("SELECT id FROM topics WHERE name LIKE '%Color_0/image/data%'").fetchone()
        ids = [i for (i,) in db.execute("SELECT id FROM messages WHERE topic_id = ? ORDER BY timestamp", (topic,))]
        db.execute("UPDATE messages SET data = ? WHERE id = ?", (b"\0" * 20, ids[6]))
    out = tmp_path / "out"
    result = CliRunner().invoke(app, ["convert", str(path), str(out)])
    assert result.exit_code == 1
    lines = [line for line in result.output.splitlines() if line.startswith("error:")]
    index = json.loads((out / "frames.json").read_text())
    written = len(index["frames"])
    assert written <= 6 and index["complete"] is False
    assert lines == [
        f"error: {path.name}: stopped after {written} frames: {path}: playback ended after 6 of the "
        "12 colour frames recorded: librealsense could not read the rest (a corrupt recording) "
        "(the frames written are complete; frames.json lists them)"
    ]
    for record_ in index["frames"]:
        read_frame(out, record_["id"])
