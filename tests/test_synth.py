"""Synthetic scenes: determinism, consistency of frames, pairs, truth and USD, and bad settings."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest
from pxr import Usd, UsdGeom
from typer.testing import CliRunner

from stbtools.cad import StrawberryShape, slab_mesh, strawberry_mesh
from stbtools.cli.synth import app
from stbtools.io.clouds import read_pair
from stbtools.io.frames import list_frames, read_camera, read_frame
from stbtools.io.masks import open_masks
from stbtools.io.meshes import write_mesh
from stbtools.segment import segment_folder
from stbtools.synth.dataset import template_points
from stbtools.synth.render import cast
from stbtools.synth.scene import SceneConfig, SceneObject, SynthScene, sample_scene
from stbtools.synth.sensor import SensorConfig, projector_shadow
from stbtools.synth.usd import read_stage_berries
from stbtools.types import Camera, Mesh

runner = CliRunner()
TINY = ["--count", "2", "--berries", "2", "4", "--leaves", "1", "3"]
VARIABLE = {"manifest.json", "batch-log.jsonl"}  # the command line and timings


def synth(*args):
    return runner.invoke(app, [str(a) for a in args])


def _error_lines(result) -> list[str]:
    return [line for line in result.output.splitlines() if line.startswith("error:")]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "a"
    result = synth("scenes", out, *TINY, "--seed", "5")
    assert result.exit_code == 0, result.output
    return out


def _files(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name not in VARIABLE
    }


def test_same_seed_same_bytes_other_seed_other_scenes(dataset, tmp_path):
    again = tmp_path / "b"
    assert synth("scenes", again, *TINY, "--seed", "5").exit_code == 0
    first, second = _files(dataset), _files(again)
    assert first.keys() == second.keys() and all(first[k] == second[k] for k in first)
    assert {"frames/rgb/000000.png", "scenes/000001.usda", "coco.json", "dataset.json"} <= first.keys()
    other = tmp_path / "c"
    assert synth("scenes", other, *TINY, "--seed", "6").exit_code == 0
    third = _files(other)
    assert third["frames/rgb/000000.png"] != first["frames/rgb/000000.png"]
    assert third["truth/000001.json"] != first["truth/000001.json"]


def test_partials_lie_on_the_posed_mesh_and_the_pose_maps_the_template(dataset):
    sensor = SensorConfig()
    checked = 0
    for truth_file in sorted((dataset / "truth").glob("*.json")):
        truth = json.loads(truth_file.read_text())
        fx = truth["camera"]["fx"]
        for berry in truth["berries"]:
            if berry["pair"] is None:
                continue
            pair = read_pair(dataset / berry["pair"])
            pose = np.array(berry["pose"])
            np.testing.assert_array_equal(pair.transform, pose)
            template = strawberry_mesh(StrawberryShape(**berry["shape"]))
            expected = template_points(template, 893) @ pose[:3, :3].T + pose[:3, 3]
            np.testing.assert_allclose(pair.complete, expected, rtol=0, atol=1e-15)
            posed = template.transformed(pose)
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(posed.vertices.astype(np.float32), posed.faces.astype(np.uint32))
            distance = scene.compute_distance(o3d.core.Tensor(pair.partial.astype(np.float32))).numpy()
            # Depth noise sigma_z = z^2 s / (f B), and 1 mm quantisation (sigma 0.29 mm).
            z = pair.partial[:, 2]
            sigma = np.hypot(z**2 * sensor.subpixel_std_px / (fx * sensor.baseline_m), sensor.depth_unit_m / 12**0.5)
            assert pair.partial.shape == (512, 3) and (distance <= 4 * sigma).all()
            checked += 1
    assert checked >= 3


def test_usd_frames_and_pairs_describe_the_same_berries(dataset):
    camera = read_camera(dataset / "frames" / "camera.json")
    coco = open_masks(dataset / "coco.json")
    ids = open_masks(dataset / "frames" / "masks")
    for frame_id in list_frames(dataset / "frames"):
        truth = json.loads((dataset / "truth" / f"{frame_id}.json").read_text())
        world_from_camera, berries, apertures = read_stage_berries(dataset / "scenes" / f"{frame_id}.usda")
        np.testing.assert_allclose(world_from_camera, truth["world_from_camera"], atol=1e-12)
        assert sorted(berries) == [b["id"] for b in truth["berries"]]
        for berry in truth["berries"]:
            label, pose = berries[berry["id"]]
            assert label == berry["label"]
            np.testing.assert_allclose(pose, berry["pose"], atol=1e-9)
            if berry["pair"]:
                np.testing.assert_allclose(read_pair(dataset / berry["pair"]).transform, pose, atol=1e-9)
        # The meshes come from the geometry sublayer: the composed points are the berry's template.
        stage = Usd.Stage.Open(str(dataset / "scenes" / f"{frame_id}.usda"))
        first = truth["berries"][0]
        points = np.array(
            UsdGeom.Mesh(stage.GetPrimAtPath(f"/World/Berries/berry_{first['id']:03d}")).GetPointsAttr().Get()
        )
        np.testing.assert_allclose(points, strawberry_mesh(StrawberryShape(**first["shape"])).vertices, atol=1e-7)
        # The USD camera's field of view is camera.json's.
        fov_usd = 2 * np.arctan(apertures["horizontalAperture"] / (2 * apertures["focalLength"]))
        assert fov_usd == pytest.approx(2 * np.arctan(camera.width / (2 * camera.fx)), abs=1e-6)  # USD stores float32
        fov_v = 2 * np.arctan(apertures["verticalAperture"] / (2 * apertures["focalLength"]))
        assert fov_v == pytest.approx(2 * np.arctan(camera.height / (2 * camera.fy)), abs=1e-6)
        # COCO and instance PNGs give the same masks, and each visible berry's mask is where its pose projects.
        frame = read_frame(dataset / "frames", frame_id)
        from_png = {i.id: i for i in ids.read(frame_id, f"{frame_id}.png", frame.depth.shape)}
        from_coco = coco.read(frame_id, f"{frame_id}.png", frame.depth.shape)
        assert len(from_coco) == len(from_png)
        for inst in from_coco:
            match = [p for p in from_png.values() if (p.mask == inst.mask).all()]
            assert len(match) == 1 and match[0].label == inst.label
        visible = {b["id"]: b for b in truth["berries"] if b["visible_pixels"]}
        assert sorted(from_png) == sorted(visible)
        for k, inst in from_png.items():
            assert inst.mask.sum() == visible[k]["visible_pixels"]
            # Every mask pixel lies inside the outline of the posed template, projected with camera.json.
            posed = strawberry_mesh(StrawberryShape(**visible[k]["shape"])).transformed(np.array(visible[k]["pose"]))
            uv = posed.vertices[:, :2] / posed.vertices[:, 2:] * [camera.fx, camera.fy] + [camera.cx, camera.cy]
            hull = cv2.convexHull(uv.astype(np.float32))
            rows, cols = np.nonzero(inst.mask)
            inside = [cv2.pointPolygonTest(hull, (float(c), float(r)), True) for r, c in zip(rows, cols)]
            assert min(inside) >= -1.0


def test_segment_reads_the_frames_folder(dataset, tmp_path):
    outcomes = segment_folder(dataset / "frames", tmp_path / "seg")
    assert [o.status for o in outcomes] == ["done", "done"]
    summary = json.loads((dataset / "dataset.json").read_text())
    assert summary["seed"] == 5 and summary["counts"]["scenes"] == 2
    assert summary["counts"]["pairs"] == sum(len(v) for v in summary["splits"].values()) >= 3


@pytest.mark.parametrize("seed", range(4))
def test_closed_form_background_gives_the_render_of_every_ray(seed):
    scene = sample_scene(seed, SceneConfig(camera="848x480"))
    depth, index, cosine = cast(scene)
    every_depth, every_index, every_cosine = cast(scene, closed_form_background=False)
    assert (every_index == len(scene.objects) - 1).mean() > 0.5  # most of the image is the plate
    assert np.array_equal(index, every_index)
    assert np.abs(depth - every_depth).max() < 1e-6 and np.abs(cosine - every_cosine).max() < 1e-5


def test_a_plate_beside_the_view_is_missed_in_closed_form():
    plate = slab_mesh(np.array([[-0.1, -0.1], [0.1, -0.1], [0.1, 0.1], [-0.1, 0.1]]), 0.01)
    moved = Mesh(plate.vertices + [0.12, 0.0, 0.5], plate.faces)  # covers only the right of the image
    berry = strawberry_mesh(StrawberryShape())
    camera = Camera(160, 120, 100.0, 100.0, 79.5, 59.5)
    scene = SynthScene(
        camera,
        np.eye(4),
        [],
        [
            SceneObject("leaf", Mesh(berry.vertices + [0, 0, 0.3], berry.faces), 0, "leaf"),
            SceneObject("background", moved, 0, "background"),
        ],
    )
    depth, index, _ = cast(scene)
    every_depth, every_index, _ = cast(scene, closed_form_background=False)
    assert (index == -1).any() and (index == 1).any() and np.array_equal(index, every_index)
    assert np.abs(depth - every_depth).max() < 1e-6


def test_projector_shadow_has_the_width_of_the_parallax():
    camera = Camera(200, 10, 100.0, 100.0, 99.5, 4.5)
    depth = np.full((10, 200), 1.0)
    depth[:, 100:150] = 0.5  # a near plate: the far wall left of it is hidden from x = +0.05 m
    shadow = projector_shadow(depth, camera, 0.05)
    # Parallax fx * b * (1/0.5 - 1/1.0) = 5 px: columns 95..99 of the wall are hidden.
    assert np.flatnonzero(shadow[0]).tolist() == [95, 96, 97, 98, 99]
    assert not shadow[:, 100:].any()


@pytest.mark.parametrize(
    "args,message",
    [
        (["--berries", "0", "3"], "berries must be >= 1, got 0"),
        (["--distance-m", "0.5", "0.3"], "--distance-m: min 0.5 is above max 0.3"),
        (["--width-m", "0.05", "0.03"], "--width-m: min 0.05 is above max 0.03"),
        (["--distance-m", "0.05", "0.3"], "--distance-m min 0.05 m puts the camera inside a berry"),
        (["--camera", "320x240"], "'320x240' is not one of '640x480', '848x480', '1280x720'"),
        (["--count", "0"], "count must be >= 1, got 0"),
    ],
)
def test_impossible_settings_fail_before_any_work(tmp_path, args, message):
    out = tmp_path / "out"
    result = synth("scenes", out, *args)
    assert result.exit_code == 2
    assert message in result.output and len(_error_lines(result)) <= 1  # ours, or the parser's "Error: ..."
    assert not out.exists()


def test_bad_templates_fail_before_any_work(tmp_path):
    mesh = strawberry_mesh()
    mm = tmp_path / "mm.ply"
    write_mesh(mm, Mesh(mesh.vertices * 1000, mesh.faces))
    result = synth("scenes", tmp_path / "out", "--template", mm)
    assert result.exit_code == 2 and _error_lines(result)[0].startswith(f"error: {mm}: extent ")
    assert "looks like millimetres (pass --from-mm to convert)" in result.output
    opened = tmp_path / "open.ply"
    write_mesh(opened, Mesh(mesh.vertices, mesh.faces[100:]))
    result = synth("scenes", tmp_path / "out", "--template", opened)
    assert result.exit_code == 2 and "the mesh is not watertight" in _error_lines(result)[0]
    assert not (tmp_path / "out").exists()


def test_a_given_template_is_used_for_every_berry(tmp_path):
    template = tmp_path / "t.ply"
    write_mesh(template, strawberry_mesh(StrawberryShape(width_m=0.03, length_m=0.036)))
    out = tmp_path / "out"
    assert synth("scenes", out, "--count", "1", "--berries", "2", "2", "--template", template).exit_code == 0
    truth = json.loads((out / "truth" / "000000.json").read_text())
    assert [b["shape"] for b in truth["berries"]] == [None, None]
    pair = read_pair(next((out / "pairs").rglob("*.npz")))
    local = (pair.complete - pair.transform[:3, 3]) @ pair.transform[:3, :3]
    np.testing.assert_allclose(np.ptp(local, axis=0)[1], 0.036, atol=0.001)


def test_partials_are_the_template_at_their_pose_seen_from_the_camera(tmp_path):
    from stbtools.align import load_template
    from stbtools.metrics import nearest_distances

    out = tmp_path / "p"
    result = synth("partials", out, "--count", "4", "--seed", "3")
    assert result.exit_code == 0, result.output
    files = sorted(out.glob("*.npz"))
    assert [f.name for f in files] == [f"partial_{k:05d}.npz" for k in range(4)]
    template = load_template("default")
    for path in files:
        pair = read_pair(path)
        # The truth is the template moved by the pose, and the partial lies on its camera-facing side.
        np.testing.assert_allclose(pair.complete, template.points @ pair.transform[:3, :3].T + pair.transform[:3, 3])
        assert 0.30 <= pair.transform[2, 3] <= 0.45
        assert np.median(nearest_distances(pair.partial, pair.complete)[0]) < 0.002
        assert pair.partial[:, 2].mean() < pair.complete[:, 2].mean()
    # Pair k depends on (seed, k) only: a longer run repeats it to the byte, and another seed differs.
    more = tmp_path / "more"
    assert synth("partials", more, "--count", "5", "--seed", "3").exit_code == 0
    assert all((more / f.name).read_bytes() == f.read_bytes() for f in files)
    other = tmp_path / "other"
    assert synth("partials", other, "--count", "1", "--seed", "4").exit_code == 0
    assert (other / files[0].name).read_bytes() != files[0].read_bytes()


def test_partials_spin_turns_the_berry_about_its_long_axis(tmp_path):
    from stbtools.align import load_template
    from stbtools.synth.partials import exact_truth_pair

    template = load_template("default")
    hanging, _ = exact_truth_pair(template, 0, 1, "hanging")
    label, _ = exact_truth_pair(template, 0, 1, "label")
    mixed_even, _ = exact_truth_pair(template, 0, 0, "mixed")
    np.testing.assert_array_equal(mixed_even.transform, exact_truth_pair(template, 0, 0, "hanging")[0].transform)
    turn = np.linalg.inv(hanging.transform) @ label.transform  # template frame: a turn about y
    angle = np.degrees(np.arctan2(turn[0, 2], turn[0, 0]))
    assert np.allclose(turn[:3, 1], [0, 1, 0], atol=1e-9) and 30 < abs(angle) < 150


def test_partials_without_flying_pixels_keep_the_pose_and_lose_the_points_off_the_surface(tmp_path):
    from stbtools.metrics import nearest_distances

    default, still = tmp_path / "default", tmp_path / "still"
    assert synth("partials", default, "--count", "3", "--seed", "3").exit_code == 0
    result = synth("partials", still, "--count", "3", "--seed", "3", "--flying-pixel-fraction", "0")
    assert result.exit_code == 0, result.output
    far = {}
    for name, folder in (("default", default), ("still", still)):
        pairs = [read_pair(path) for path in sorted(folder.glob("*.npz"))]
        far[name] = [int((nearest_distances(p.partial, p.complete)[0] > 0.003).sum()) for p in pairs]
    # Seed 3's pairs 0 and 2 have points flown off the leaf's edge (3 and 19 more than 3 mm off the
    # surface); without flying pixels none is, and the poses and truths are the same.
    assert far["default"][0] > 0 and far["default"][2] > 0 and far["still"] == [0, 0, 0]
    for path in sorted(default.glob("*.npz")):
        np.testing.assert_array_equal(read_pair(path).transform, read_pair(still / path.name).transform)


def test_partials_with_a_missing_template_fail_in_one_line(tmp_path):
    result = synth("partials", tmp_path / "out", "--template", tmp_path / "none.ply")
    assert result.exit_code == 2 and "no such template file" in _error_lines(result)[0]
    assert len(_error_lines(result)) == 1 and not (tmp_path / "out").exists()


def test_coco_image_ids_are_unique_across_the_dataset(dataset):
    merged = json.loads((dataset / "coco.json").read_text())
    per_scene = [json.loads(p.read_text()) for p in sorted((dataset / "coco").glob("*.json"))]
    ids = [doc["images"][0]["id"] for doc in per_scene]
    assert ids == [1, 2] and [i["id"] for i in merged["images"]] == ids
    assert all(a["image_id"] == doc["images"][0]["id"] for doc in per_scene for a in doc["annotations"])


@pytest.mark.filterwarnings("ignore:__array__ implementation:DeprecationWarning")  # pycocotools under numpy 2
def test_segment_scores_the_true_masks_against_coco_json(dataset, tmp_path):
    """The frames' own masks are the truth's: every kept berry matches at IoU 1, so each class's AR
    is its share of the true masks kept and its AP the share of COCO's 101 recall points up to it."""
    pytest.importorskip("pycocotools")
    from stbtools.segment import SegmentConfig

    config = SegmentConfig(truth=str(dataset / "coco.json"))
    outcomes = segment_folder(dataset / "frames", tmp_path / "seg", config)
    assert [o.status for o in outcomes] == ["done", "done"]
    scores = json.loads((tmp_path / "seg" / "mask-ap.json").read_text())
    truth = json.loads((dataset / "coco.json").read_text())
    kept = {"ripe": 0, "unripe": 0}
    for frame in ("000000", "000001"):
        for instance in json.loads((tmp_path / "seg" / frame / "instances.json").read_text())["instances"]:
            kept[instance["label"]] += 1
    true = {"ripe": sum(a["category_id"] == 1 for a in truth["annotations"]),
            "unripe": sum(a["category_id"] == 2 for a in truth["annotations"])}  # fmt: skip
    recall = [kept[c] / true[c] for c in true if true[c]]
    assert scores["detections"] == sum(kept.values()) and scores["truth_masks"] == sum(true.values())
    assert scores["ar100"] == pytest.approx(np.mean(recall), abs=1e-6)
    assert scores["ap"] == pytest.approx(
        np.mean([(np.linspace(0, 1, 101) <= r).sum() / 101 if r else 0.0 for r in recall]), abs=1e-6
    )
