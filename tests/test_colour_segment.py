"""The colour segmenter on drawn scenes with known answers, and on the published real lab frames."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from helpers import BACKGROUND_HSV, RIPE_HSV, UNRIPE, _ellipse, drawn_scene

from stbtools.colour_segment import ColourSegmentConfig, draw_instances, segment_by_colour
from stbtools.errors import InputError
from stbtools.types import Camera, Instance


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return (a & b).sum() / (a | b).sum()


@pytest.mark.parametrize("size", [(640, 480), (1280, 720)])
def test_drawn_berries_found_once_each_with_their_label(size):
    rgb, berries, decoys = drawn_scene(size)
    found = segment_by_colour(rgb)
    assert len(found) == len(berries), [(f.label, f.mask.sum()) for f in found]
    for label, truth in berries:
        best = max(found, key=lambda f: _iou(f.mask, truth))
        assert best.label == label
        assert _iou(best.mask, truth) > 0.8
    for inst in found:  # the panel, the leaves and the lemon are not berries
        assert (inst.mask & decoys).sum() < 0.02 * inst.mask.sum()


def test_instances_are_numbered_left_to_right_with_disjoint_masks():
    rgb, berries, _ = drawn_scene()
    found = segment_by_colour(rgb)
    assert [f.id for f in found] == list(range(1, len(berries) + 1))
    centres_x = [np.nonzero(f.mask)[1].mean() for f in found]
    assert centres_x == sorted(centres_x)
    assert sum(f.mask.astype(int) for f in found).max() == 1
    for f in found:
        assert f.mask.shape == rgb.shape[:2] and f.mask.dtype == bool
        assert f.class_name == f.label and 0.0 <= f.score <= 1.0


def test_output_is_deterministic_and_input_untouched():
    rgb, _, _ = drawn_scene(seed=3)
    before = rgb.copy()
    first, second = segment_by_colour(rgb), segment_by_colour(rgb)
    np.testing.assert_array_equal(rgb, before)
    assert [(f.id, f.label, f.score) for f in first] == [(f.id, f.label, f.score) for f in second]
    assert all(np.array_equal(a.mask, b.mask) for a, b in zip(first, second))


def test_a_blank_wall_has_no_berries():
    assert segment_by_colour(np.full((480, 640, 3), 150, np.uint8)) == []


def test_config_thresholds_are_used():
    rgb, _, _ = drawn_scene()
    # With the ripe band's saturation floor above every pixel, only the unripe berries remain.
    found = segment_by_colour(rgb, ColourSegmentConfig(ripe_sat_min=255))
    assert [f.label for f in found] == ["unripe"] * len(UNRIPE)


@pytest.mark.parametrize(
    "bad",
    [
        np.zeros((48, 64), np.uint8),
        np.zeros((48, 64, 4), np.uint8),
        np.zeros((48, 64, 3), np.float32),
        np.zeros((48, 64, 3), np.uint16),
        np.zeros((0, 64, 3), np.uint8),
        [[[0, 0, 0]]],
    ],
    ids=["grey", "rgba", "float32", "uint16", "empty", "list"],
)
def test_bad_images_raise_input_error(bad):
    with pytest.raises(InputError, match=r"\(h, w, 3\) uint8"):
        segment_by_colour(bad)


def test_touching_berries_are_split_and_attached_trim_stripped():
    hsv = np.empty((480, 640, 3), np.uint8)
    hsv[:] = BACKGROUND_HSV
    pair = _ellipse((640, 480), (200, 240), (14, 14)) | _ellipse((640, 480), (226, 240), (14, 14))
    berry = _ellipse((640, 480), (420, 240), (14, 17))
    hsv[pair | berry] = RIPE_HSV
    hsv[257:262, 330:520] = RIPE_HSV  # a 5 px red trim line under the berry, touching it
    found = segment_by_colour(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB))
    assert len(found) == 3
    left, right, single = found
    assert np.nonzero(left.mask)[1].max() <= np.nonzero(right.mask)[1].min()  # cut between the two
    assert _iou(single.mask, berry) > 0.8


# --- with depth -------------------------------------------------------------------------------
CAMERA = Camera(640, 480, 612.0, 611.0, 320.0, 240.0, 1000.0)
WALL_M = 0.6


def _depth_scene(berries, wall_m=WALL_M, seed=0):
    """RGB and float32 depth of discs in front of a grey wall: berries given as (centre px, centre
    depth m, radius m, HSV, "sphere" or "flat"); a sphere bulges towards the camera, a flat disc
    is a card at the centre depth. Depth noise grows as z^2, as a stereo sensor's does."""
    hsv = np.empty((480, 640, 3), np.uint8)
    hsv[:] = BACKGROUND_HSV
    depth = np.full((480, 640), wall_m, np.float64)
    rows, cols = np.mgrid[:480, :640]
    masks = []
    for (u, v), z, radius_m, colour, form in berries:
        r_px = CAMERA.fx * radius_m / z
        rho2 = ((cols - u) ** 2 + (rows - v) ** 2) / r_px**2
        mask = rho2 <= 1
        surface = z - radius_m * np.sqrt(np.clip(1 - rho2, 0, 1)) if form == "sphere" else np.full_like(depth, z)
        depth[mask] = np.minimum(depth[mask], surface[mask])
        hsv[mask] = colour
        masks.append(mask)
    rng = np.random.default_rng(seed)
    depth += rng.normal(0, 1, depth.shape) * 0.0016 * depth**2  # 0.08 px disparity noise, 50 mm baseline
    rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    return rgb, np.round(depth, 3).astype(np.float32), masks  # 1 mm steps, as 16-bit depth


PALE_HSV = (25, 30, 220)
GREEN_HSV = (43, 135, 180)  # one uniform green, no yellow tip: colour alone takes it for a leaf


def test_with_depth_size_limits_follow_the_distance():
    # A 44 mm berry at 0.2 m covers 3.8 % of the image, three times the colour-only limit; a 24 mm
    # one at 0.55 m covers 0.2 %. Both are berry-sized at their depths.
    near, far = ((200, 240), 0.2, 0.022, RIPE_HSV, "sphere"), ((480, 240), 0.55, 0.012, RIPE_HSV, "sphere")
    rgb, depth, (near_mask, far_mask) = _depth_scene([near, far])
    assert near_mask.mean() > 3 * ColourSegmentConfig().max_area_fraction
    alone = segment_by_colour(rgb)
    assert [_iou(f.mask, far_mask) > 0.8 for f in alone] == [True]  # the near berry is "too large"
    found = segment_by_colour(rgb, depth_m=depth, camera=CAMERA)
    assert len(found) == 2 and all(f.label == "ripe" for f in found)
    assert _iou(found[0].mask, near_mask) > 0.9 and _iou(found[1].mask, far_mask) > 0.8
    # A red disc far too large for a berry at its depth is refused with depth as without.
    rgb, depth, _ = _depth_scene([((320, 240), 0.5, 0.06, RIPE_HSV, "sphere")])
    assert segment_by_colour(rgb, depth_m=depth, camera=CAMERA) == []


def test_with_depth_flat_things_are_not_berries_and_bulging_ones_are():
    layout = [
        ((120, 240), 0.35, 0.016, GREEN_HSV, "sphere"),
        ((280, 240), 0.35, 0.016, GREEN_HSV, "flat"),  # a round leaf, or a printed berry
        ((440, 240), 0.35, 0.016, PALE_HSV, "sphere"),  # a white (unripe) berry
        ((560, 240), 0.35, 0.016, PALE_HSV, "flat"),  # a pale card
        ((320, 100), 0.35, 0.016, RIPE_HSV, "flat"),
    ]
    rgb, depth, masks = _depth_scene(layout)
    # To colour alone uniform green and pale are no berries, and a red card is one.
    assert [_iou(f.mask, masks[4]) > 0.8 for f in segment_by_colour(rgb)] == [True]
    found = segment_by_colour(rgb, depth_m=depth, camera=CAMERA)
    assert [f.label for f in found] == ["unripe", "unripe"]
    assert _iou(found[0].mask, masks[0]) > 0.85 and _iou(found[1].mask, masks[2]) > 0.85


def test_with_depth_a_berry_parts_from_a_wall_of_its_colour():
    # A pale berry on a pale wall: colour has no edge between them, depth does.
    hsv_wall = (25, 25, 200)
    berry = ((320, 240), 0.3, 0.016, PALE_HSV, "sphere")
    rgb, depth, (mask,) = _depth_scene([berry], wall_m=0.34)
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    hsv[~mask] = hsv_wall
    rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    (found,) = segment_by_colour(rgb, depth_m=depth, camera=CAMERA)
    assert _iou(found.mask, mask) > 0.85


def test_with_depth_a_piece_without_depth_falls_back_to_colour_alone():
    rgb, berries, _ = drawn_scene()
    no_depth = np.zeros(rgb.shape[:2], np.float32)
    alone, fallback = segment_by_colour(rgb), segment_by_colour(rgb, depth_m=no_depth, camera=CAMERA)
    assert [(f.label, f.mask.sum()) for f in fallback] == [(f.label, f.mask.sum()) for f in alone]


@pytest.mark.parametrize(
    "depth, camera",
    [(np.zeros((48, 64), np.float32), CAMERA), (np.zeros((480, 640), np.float32), None)],
    ids=["wrong-shape", "no-camera"],
)
def test_depth_needs_the_image_shape_and_a_camera(depth, camera):
    rgb, _, _ = drawn_scene()
    with pytest.raises(InputError, match="depth of shape"):
        segment_by_colour(rgb, depth_m=depth, camera=camera)


@pytest.mark.slow
def test_recall_on_synthetic_frames_with_depth():
    """Frames of `synth scenes` (default settings, four seeds): berries with at least 200 visible
    pixels, found with IoU >= 0.5 and the right label. Measured: ripe 40 of 46 with depth (29
    colour alone), unripe 30 of 32 (0: uniform greens and white berries); bench/bench_colour_segment.py
    gives 20 seeds."""
    from stbtools.cad import ShapeRanges
    from stbtools.synth.dataset import make_scene, scene_seed
    from stbtools.synth.scene import SceneConfig
    from stbtools.synth.sensor import SensorConfig

    found, total = {"ripe": 0, "unripe": 0}, {"ripe": 0, "unripe": 0}
    for seed in range(4):
        for k in range(5):
            scene, ideal, frame = make_scene(f"{k}", scene_seed(seed, k), SceneConfig(), ShapeRanges(), SensorConfig())
            instances = segment_by_colour(frame.rgb, depth_m=frame.depth_m(), camera=frame.camera)
            for berry in scene.berries:
                truth = ideal.instance_ids == berry.id
                if truth.sum() >= 200:
                    total[berry.label] += 1
                    found[berry.label] += any(i.label == berry.label and _iou(i.mask, truth) >= 0.5 for i in instances)
    assert total == {"ripe": 46, "unripe": 32}
    assert found["ripe"] >= 39 and found["unripe"] >= 28, found


def test_overlay_fills_in_contrasting_colours_and_keeps_labels_inside_and_apart():
    grey = np.full((120, 200, 3), 128, np.uint8)
    # Two berries side by side at the top edge: their labels would leave the image and overlap.
    masks = [_ellipse((200, 120), (30, 20), (15, 15)), _ellipse((200, 120), (50, 20), (15, 15))]
    instances = [Instance(1, "ripe", 0.9, masks[0], "ripe"), Instance(2, "unripe", 0.8, masks[1], "unripe")]
    overlay = draw_instances(grey, instances)
    assert overlay.shape == grey.shape and overlay.dtype == np.uint8
    assert (grey == 128).all()  # the input is not drawn on
    # White text on dark boxes: the neutral pixels that are not the grey of the image.
    spread = overlay.astype(int).max(axis=2) - overlay.astype(int).min(axis=2)
    labels = (spread < 8) & (overlay[..., 0] != 128)
    ripe, unripe = overlay[masks[0] & ~labels].astype(int), overlay[masks[1] & ~labels].astype(int)
    assert np.median(ripe[:, 2] - ripe[:, 0]) > 50  # cyan on a red berry: blue over red
    assert np.median(unripe[:, 0] - unripe[:, 1]) > 50  # magenta on a green berry: red over green
    # Two label boxes, apart (two connected pieces) and whole inside the image (each as wide as
    # its text: the box of "2 unripe" wider than that of "1 ripe").
    count, pieces, stats, _ = cv2.connectedComponentsWithStats(labels.astype(np.uint8))
    assert count == 3, count
    widths = sorted(stats[1:, cv2.CC_STAT_WIDTH])
    assert 25 < widths[0] < widths[1] < 100
    np.testing.assert_array_equal(draw_instances(grey, []), grey)


# --- the real lab frames ----------------------------------------------------------------------
# Read by eye from every frame of seed-data/real-rgb (640x480): each clearly visible berry as
# "r" (ripe) or "u" (unripe) and its approximate centre in pixels (x, y). The rig holds, left to
# right, ripe 1 (pale, large calyx), ripe 2, ripe 3, the unripe berry (green shoulders, yellow and
# orange tip) and ripe 5; the camera moves, so some overlap, blur or leave the frame.
GOLDEN = {
    0: "r360,377 r417,345 r476,345 u503,360 r572,372",
    1: "r339,327 r392,297 r443,298 u468,312 r530,325",
    2: "r358,286 r404,255 r434,261 u460,273 r507,289",  # red strip on the pillar at left
    3: "r278,247 r313,214 r335,220 u359,230 r396,240",  # 2 and 3 overlap
    4: "r321,310 r355,277 u386,293 r419,303",  # 3 hidden behind 2; motion blur
    5: "r288,349 r313,318 u335,343 r364,354",  # 3 hidden behind 2; yellow toy on the bookshelf
    6: "r368,404 r380,365 u397,393 r414,400",  # strong blur; 2 seen above 1's calyx
    7: "",  # leaves and a ceiling light only
    8: "r608,232",
    9: "r531,359 r575,324 r620,325",  # dark red panel on the pillar
    10: "r297,343 r347,316 r405,317 u428,330 r492,343",
    11: "r322,243 r371,218 r435,221 u454,232 r522,246",
    12: "r266,292 r316,270 r381,276 u398,290 r466,306",  # blur
    13: "r269,254 r319,226 r398,230 u414,249 r491,263",  # 3 half behind the unripe berry; red trim
    14: "r296,214 r333,180 r407,176 u421,197 r483,209",  # as 13, closer; wooden bookshelf
    15: "r262,317 r283,284 r356,276 u331,308 r370,320",  # 3 peeks out behind; monitor trim
    16: "r273,272 r317,250 r398,262 u404,285 r473,315",  # strong blur
    17: "r340,328 r395,302 r445,303 u473,315 r536,329",
}
# Places where a detection is neither required nor an error: too blurred or cut to call.
AMBIGUOUS = {
    6: [(361, 371)],  # left of a stem, beside berry 2: the same berry or berry 3
    8: [(635, 196)],  # a berry cut by the right image border
}
KNOWN_MISSES = {3: "berries 2 and 3 overlap with no neck between them and come back as one mask"}
TOLERANCE_PX = 10.0


def _golden(frame: int) -> list[tuple[str, float, float]]:
    return [("ripe" if e[0] == "r" else "unripe", *map(float, e[1:].split(","))) for e in GOLDEN[frame].split()]


def _mismatches(frame: int, found: list[Instance]) -> list[str]:
    """What differs between the detections and the golden berries of ``frame``, as messages."""
    centres = [np.nonzero(f.mask)[::-1] for f in found]
    centres = [(cols.mean(), rows.mean()) for cols, rows in centres]
    unused, problems = set(range(len(found))), []
    for label, x, y in _golden(frame):
        near = [i for i in unused if np.hypot(centres[i][0] - x, centres[i][1] - y) <= TOLERANCE_PX]
        if not near:
            problems.append(f"missed {label} berry at ({x:.0f}, {y:.0f})")
            continue
        i = min(near, key=lambda i: np.hypot(centres[i][0] - x, centres[i][1] - y))
        unused.discard(i)
        if found[i].label != label:
            problems.append(f"{label} berry at ({x:.0f}, {y:.0f}) labelled {found[i].label}")
    for i in sorted(unused):
        x, y = centres[i]
        if not any(np.hypot(x - ax, y - ay) <= TOLERANCE_PX for ax, ay in AMBIGUOUS.get(frame, [])):
            problems.append(f"extra {found[i].label} detection at ({x:.0f}, {y:.0f})")
    return problems


@pytest.mark.parametrize(
    "frame",
    [
        pytest.param(n, marks=pytest.mark.xfail(strict=True, reason=KNOWN_MISSES[n])) if n in KNOWN_MISSES else n
        for n in GOLDEN
    ],
)
def test_real_frames_match_the_golden_table(frame, seed_data):
    folder = seed_data / "real-rgb"
    if not folder.is_dir():
        pytest.skip(f"seed data not found at {folder}")
    bgr = cv2.imread(str(folder / f"color_frame_{frame:04d}.png"))
    assert bgr is not None, f"cannot read frame {frame} in {folder}"
    found = segment_by_colour(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    assert _mismatches(frame, found) == []
