"""RealSense recordings: a .db3 recorded here with a pyrealsense2 software device (no camera) and
read back through playback, values exact."""

from __future__ import annotations

import json
import sqlite3

import numpy as np
import pytest
from helpers import RS_H, RS_W, record_realsense
from typer.testing import CliRunner

from stbtools.capture import CaptureConfig, capture_folder, detect, open_source
from stbtools.cli.capture import app
from stbtools.io.frames import list_frames, read_camera, read_frame

rs = pytest.importorskip("pyrealsense2")


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("rs") / "capture.db3"
    return path, record_realsense(path)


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
    assert (camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy) == (
        RS_W,
        RS_H,
        50.0,
        51.0,
        31.5,
        23.5,
    )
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
    record_realsense(path, frames=2, depth_size=(RS_W // 2, RS_H // 2), depth_value=800)
    source = open_source(path)
    assert "depth aligned to colour" in source.notes
    capture_folder(path, tmp_path / "out")
    depth = read_frame(tmp_path / "out", "000000").depth
    assert depth.shape == (RS_H, RS_W)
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
    record_realsense(path, frames=12)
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
