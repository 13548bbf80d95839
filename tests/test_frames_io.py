"""The frames folder: exact round trips and every kind of broken input named clearly."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from stbtools.errors import InputError
from stbtools.io.frames import list_frames, read_camera, read_frame, write_frame
from stbtools.types import Camera, Frame

CAMERA = Camera(64, 48, 60.0, 61.0, 31.5, 23.5, 1000.0)


def _frame(depth=None) -> Frame:
    rng = np.random.default_rng(0)
    depth = rng.integers(300, 900, (48, 64)).astype(np.uint16) if depth is None else depth
    return Frame("f0", rng.integers(0, 256, (48, 64, 3)).astype(np.uint8), depth, CAMERA)


@pytest.fixture
def folder(tmp_path):
    (tmp_path / "camera.json").write_text(json.dumps(CAMERA.to_dict()))
    write_frame(tmp_path, _frame())
    return tmp_path


def test_round_trip_is_bit_exact(folder):
    back = read_frame(folder, "f0")
    np.testing.assert_array_equal(back.depth, _frame().depth)
    np.testing.assert_array_equal(back.rgb, _frame().rgb)
    assert back.camera == CAMERA and list_frames(folder) == ["f0"]


def test_float_depth_keeps_nan_as_holes(folder):
    depth = np.full((48, 64), 0.5, np.float32)
    depth[:5] = np.nan
    write_frame(folder, _frame(depth))
    (folder / "depth" / "f0.png").unlink()
    back = read_frame(folder, "f0")
    assert back.depth.dtype == np.float32
    assert np.isnan(back.depth[:5]).all() and (back.depth_m()[:5] == 0).all()


@pytest.mark.parametrize(
    "content,message",
    [
        (None, "missing camera intrinsics"),
        ("{not json", "malformed JSON"),
        ('{"width": 64, "height": 48, "fx": 60}', "missing intrinsics: fy, cx, cy"),
        ('{"width": 64.5, "height": 48, "fx": 60, "fy": 60, "cx": 1, "cy": 1}', "must be numbers"),
        ('{"width": 64, "height": 48, "fx": -60, "fy": 60, "cx": 1, "cy": 1}', "must be positive"),
    ],
)
def test_bad_camera_json(folder, content, message):
    path = folder / "camera.json"
    path.unlink()
    if content is not None:
        path.write_text(content)
    with pytest.raises(InputError, match=message) as err:
        read_camera(path)
    assert err.value.path == path


def _expect(folder, relative, message):
    with pytest.raises(InputError, match=message) as err:
        read_frame(folder, "f0")
    assert err.value.path == folder / relative
    assert "\n" not in str(err.value)


def test_rgb_and_depth_of_different_sizes(folder):
    cv2.imwrite(str(folder / "depth" / "f0.png"), np.ones((40, 64), np.uint16))
    _expect(folder, "depth/f0.png", "image is 64x40 but camera.json says 64x48")


def test_depth_that_is_not_16_bit(folder):
    cv2.imwrite(str(folder / "depth" / "f0.png"), np.ones((48, 64), np.uint8))
    _expect(folder, "depth/f0.png", "must be 16-bit, got 8-bit")


def test_all_zero_depth(folder):
    cv2.imwrite(str(folder / "depth" / "f0.png"), np.zeros((48, 64), np.uint16))
    _expect(folder, "depth/f0.png", "no valid measurement")


def test_all_nan_float_depth(folder):
    (folder / "depth" / "f0.png").unlink()
    np.save(folder / "depth" / "f0.npy", np.full((48, 64), np.nan, np.float32))
    _expect(folder, "depth/f0.npy", "no valid measurement")


def test_float_depth_in_millimetres(folder):
    (folder / "depth" / "f0.png").unlink()
    np.save(folder / "depth" / "f0.npy", np.full((48, 64), 450.0, np.float32))
    _expect(folder, "depth/f0.npy", "is it millimetres")


def test_truncated_png(folder):
    path = folder / "rgb" / "f0.png"
    path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    _expect(folder, "rgb/f0.png", "truncated PNG")


def test_missing_depth(folder):
    (folder / "depth" / "f0.png").unlink()
    _expect(folder, "depth/f0.png", "missing depth image")


def test_image_size_differs_from_camera_json(folder):
    (folder / "camera.json").write_text(json.dumps({**CAMERA.to_dict(), "width": 640}))
    _expect(folder, "rgb/f0.png", "camera.json says 640x48")


def test_unreadable_or_empty_folder(tmp_path):
    with pytest.raises(InputError, match="no such directory"):
        list_frames(tmp_path / "nope")
    (tmp_path / "rgb").mkdir()
    with pytest.raises(InputError, match="no colour images"):
        list_frames(tmp_path)
