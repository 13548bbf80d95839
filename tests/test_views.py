"""Several registered views of one scene (`synth scenes --views 3`): `stbtools run` fuses them
before completion and planning, and `dataset export --layout prbonn` writes them as the PRBonn
fruit layout, loaded here by a faithful copy of its development kit's loader."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from scipy.spatial import cKDTree
from typer.testing import CliRunner

from stbtools.cli.dataset import app as dataset_app
from stbtools.cli.run import app as run_app
from stbtools.dataset import ExportConfig, export_folder
from stbtools.fuse import FuseConfig, associate, fuse_folder
from stbtools.geometry import transform_points
from stbtools.io.clouds import read_pair
from stbtools.io.documents import read_instances, read_plan, read_run_summary
from stbtools.io.frames import read_camera, read_frame
from stbtools.io.masks import open_masks
from stbtools.io.scene import read_scene
from stbtools.io.truth import read_scene_truth, read_synth_truth
from stbtools.plan.world import find_scenes, load_world
from stbtools.segment import segment_folder
from stbtools.synth.dataset import SynthConfig, synthesize_folder
from stbtools.synth.scene import SceneConfig

o3d = pytest.importorskip("open3d")
pytest.importorskip("pxr")
pytest.importorskip("coal")

SCENE = "000000"
VIEWS = [SCENE, f"{SCENE}_v1", f"{SCENE}_v2"]


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    out = tmp_path_factory.mktemp("views")
    synthesize_folder(out, SynthConfig(count=1, seed=4, views=3, scene=SceneConfig(layout="cluster", berries=(6, 6))))
    return out


# --- run: the views fused before completion and planning ------------------------------------------


def test_run_fuses_the_views_of_a_scene_and_plans_once_on_them(scenes, tmp_path):
    config = tmp_path / "c.toml"
    config.write_text('[complete]\nmethod = "ellipsoid"\n')
    out = tmp_path / "run"
    result = CliRunner().invoke(run_app, [str(scenes / "frames"), str(out), "--config", str(config)])
    assert result.exit_code == 0, result.output
    summary = read_run_summary(out / "summary.json")
    assert [(r.frame, r.views) for r in summary.per_frame] == [(SCENE, VIEWS)]
    assert sorted(p.name for p in (out / "plans").iterdir() if p.is_dir()) == [SCENE]
    fused = read_instances(out / "fused" / SCENE / "instances.json")
    truth = read_synth_truth(scenes / "truth" / f"{SCENE}.json")
    assert fused.views == VIEWS and np.allclose(fused.camera_to_base, truth.camera_to_base)
    # The planner is given view 0's mount, and every fused berry lies on its true surface (view 0's frame).
    scene = read_scene(out / "completed" / SCENE / "scene.json")
    assert np.allclose(scene.camera_to_base, truth.camera_to_base) and scene.views == tuple(VIEWS)
    plan = read_plan(out / "plans" / SCENE / "plan.json")  # the plan names its scene, which names the views
    assert read_scene(plan.scene).views == tuple(VIEWS)
    world = load_world(find_scenes(scenes)[0])
    single = {r.id: r.points for r in read_instances(out / "segmented" / SCENE / "instances.json").instances}
    more = 0
    for record in fused.instances:
        points = read_scene(out / "fused" / SCENE).berries
        cloud = next(b.points for b in points if b.id == record.id)
        distance, _ = cKDTree(world.fruit[record.id]).query(cloud)
        assert np.median(distance) < 0.0015, record.id
        if len(record.views) > 1 and record.id in single:
            more += record.points > single[record.id]
    assert more >= 2  # berries seen again from the side gain points
    assert set(r.id for r in fused.instances) > set(single)  # and some that view 0 did not detect are found


def test_fusing_one_view_keeps_view_0_as_it_was_segmented(scenes, tmp_path):
    segment_folder(scenes / "frames", tmp_path / "seg")
    fuse_folder(tmp_path / "seg", tmp_path / "one", FuseConfig(views=1), frames=scenes / "frames")
    assert sorted(p.name for p in (tmp_path / "one").iterdir() if p.is_dir()) == [SCENE]
    alone = read_instances(tmp_path / "one" / SCENE / "instances.json")
    assert alone.views == [SCENE] and all(r.views == [SCENE] for r in alone.instances)
    segmented = read_scene(tmp_path / "seg" / SCENE)
    for berry in read_scene(tmp_path / "one" / SCENE).berries:
        assert np.array_equal(berry.points, next(b.points for b in segmented.berries if b.id == berry.id))


def test_cli_fuse_writes_what_run_fuses_and_says_when_nothing_is_fused(scenes, tmp_path):
    from stbtools.cli.fuse import app as fuse_app

    segment_folder(scenes / "frames", tmp_path / "seg")
    fuse_folder(tmp_path / "seg", tmp_path / "lib", frames=scenes / "frames")
    result = CliRunner().invoke(
        fuse_app, [str(tmp_path / "seg"), str(tmp_path / "cli"), "--frames", str(scenes / "frames")]
    )
    assert result.exit_code == 0, result.output
    fused = read_instances(tmp_path / "cli" / SCENE / "instances.json")
    counts = [len(r.views) for r in fused.instances]
    assert f"{len(counts)} berries: {counts.count(3)} seen in 3 views" in result.output
    assert "stands alone" not in result.output and f"stbtools complete {tmp_path / 'cli'}" in result.output
    for name in os.listdir(tmp_path / "lib" / SCENE):  # the same bytes as the library's (and run's) fuse
        assert (tmp_path / "cli" / SCENE / name).read_bytes() == (tmp_path / "lib" / SCENE / name).read_bytes()
    alone = CliRunner().invoke(fuse_app, [str(tmp_path / "seg"), str(tmp_path / "one"), "--frames",
                                          str(scenes / "frames"), "--views", "1"])  # fmt: skip
    assert alone.exit_code == 0 and "every frame stands alone" in alone.output
    missing = CliRunner().invoke(fuse_app, [str(tmp_path / "seg"), str(tmp_path / "none"), "--frames", str(tmp_path)])
    assert missing.exit_code != 0 and "frames.json" in missing.output and len(missing.output.strip().splitlines()) == 1


# --- export --layout prbonn, read by the PRBonn loader's logic -------------------------------------


class ShapeCompletionDataset:
    """The loader of PRBonn's shape_completion_toolkit (dataloader.py), its behaviour rewritten:
    fruits are the folders of ``<root>/<split>``; frames are the files of ``input/masks``, each
    with ``poses/<frame>.txt`` (np.loadtxt), ``color/<frame>.png`` (cv2, BGR to RGB),
    ``depth/<frame>.npy`` and the mask (cv2 grayscale); K is ``intrinsic_matrix`` reshaped
    column-major; each frame's depth times its mask goes through Open3D at depth_scale 1 and
    depth_trunc 1.0 with the pose's inverse as extrinsic, the frames' clouds summed."""

    def __init__(self, data_source, split="train"):
        self.fruit_list = {
            fid: os.path.join(data_source, split, fid) for fid in os.listdir(os.path.join(data_source, split))
        }

    @staticmethod
    def load_k(path):
        with open(path) as f:
            return np.reshape(json.load(f)["intrinsic_matrix"], (3, 3), order="F")

    def __getitem__(self, fid):
        import cv2

        root = self.fruit_list[fid]
        k = self.load_k(os.path.join(root, "input/intrinsic.json"))
        pcd, frames = o3d.geometry.PointCloud(), {}
        for frameid in os.listdir(os.path.join(root, "input/masks/")):
            pose = np.loadtxt(os.path.join(root, "input/poses/", frameid.replace("png", "txt")))
            rgb = cv2.cvtColor(cv2.imread(os.path.join(root, "input/color/", frameid)), cv2.COLOR_BGR2RGB)
            depth = np.load(os.path.join(root, "input/depth/", frameid.replace("png", "npy")))
            mask = cv2.imread(os.path.join(root, "input/masks/", frameid), cv2.IMREAD_GRAYSCALE)
            rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
                o3d.geometry.Image(rgb), o3d.geometry.Image(depth * mask), depth_scale=1, depth_trunc=1.0,
                convert_rgb_to_intensity=False,
            )  # fmt: skip
            intrinsic = o3d.camera.PinholeCameraIntrinsic()
            intrinsic.set_intrinsics(height=rgb.shape[0], width=rgb.shape[1], fx=k[0, 0], fy=k[1, 1], cx=k[0, 2],
                                     cy=k[1, 2])  # fmt: skip
            pcd += o3d.geometry.PointCloud.create_from_rgbd_image(rgbd, intrinsic, np.linalg.inv(pose))
            frames[frameid.replace("png", "")] = {"rgb": rgb, "depth": depth, "mask": mask, "pose": pose}
        gt = o3d.io.read_point_cloud(os.path.join(root, "gt/pcd/fruit.ply"))
        return {"groundtruth_pcd": gt, "rgbd_pcd": pcd, "rgbd_intrinsic": k, "rgbd_frames": frames}


def test_prbonn_export_loads_in_the_prbonn_loader_as_the_views_saw_each_berry(scenes, tmp_path):
    out = tmp_path / "prbonn"
    outcomes = export_folder(scenes, out, ExportConfig(layout="prbonn"))
    assert outcomes and all(o.status == "done" for o in outcomes)
    truth = read_synth_truth(scenes / "truth" / f"{SCENE}.json")
    owners = {b["pair"]: b["id"] for b in read_scene_truth(scenes / "truth" / f"{SCENE}.json")["berries"] if b["pair"]}
    camera = read_camera(scenes / "frames" / "camera.json")
    masks = open_masks(scenes / "frames" / "masks")
    fruits = 0
    for split in ("train", "val", "test"):
        if not (out / split).is_dir():
            continue
        dataset = ShapeCompletionDataset(str(out), split)
        for fid in dataset.fruit_list:
            fruits += 1
            item = dataset[fid]
            pair_name = next(p for p in owners if p.endswith(f"/{fid}.npz"))
            berry = owners[pair_name]
            complete = read_pair(scenes / pair_name).complete
            gt = np.asarray(item["groundtruth_pcd"].points)
            assert np.allclose(gt, transform_points(truth.camera_to_base, complete), atol=1e-6)
            assert np.allclose(
                item["rgbd_intrinsic"], [[camera.fx, 0, camera.cx], [0, camera.fy, camera.cy], [0, 0, 1]]
            )
            # The loader's cloud is every pixel of the berry's mask in each view that shows it, posed in the base frame.
            expected = []
            for view, camera_to_base in truth.views:
                frame = read_frame(scenes / "frames", view, camera)
                mask = next((d.mask for d in masks.read(view, f"{view}.png", frame.depth.shape) if d.id == berry), None)
                if mask is None or not mask.any():
                    assert f"{view}." not in item["rgbd_frames"]
                    continue
                assert np.allclose(item["rgbd_frames"][f"{view}."]["pose"], camera_to_base)
                depth = frame.depth_m()
                pixels = np.flatnonzero(mask & (depth > 0) & (depth <= 1.0))
                expected.append(transform_points(camera_to_base, camera.backproject(depth, pixels)))
            loaded = np.asarray(item["rgbd_pcd"].points)
            expected = np.concatenate(expected)
            assert len(loaded) == len(expected) > 100
            assert cKDTree(expected).query(loaded)[0].max() < 1e-5
            assert np.median(cKDTree(gt).query(loaded)[0]) < 0.0015  # and it lies on the berry's true surface
    assert fruits == len(owners) == len(outcomes)


def test_cli_prbonn_export_of_plain_pairs_is_one_error_line(tmp_path):
    pairs = tmp_path / "pairs"
    pairs.mkdir()
    result = CliRunner().invoke(dataset_app, ["export", str(pairs), str(tmp_path / "out"), "--layout", "prbonn"])
    assert result.exit_code == 2, result.output
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "the prbonn layout needs RGB-D views" in errors[0], result.output


def test_associate_matches_by_centroid_and_label_one_assignment_per_view():
    view0 = {1: ("ripe", np.array([0.0, 0.0, 0.4])), 2: ("ripe", np.array([0.03, 0.0, 0.4]))}
    # Another detector's numbering: 7 is berry 2 seen 6 mm off, 9 is berry 1; 4 is berry 1's
    # position but unripe (no match: a new berry), 1 is a berry nobody saw before.
    view1 = {7: ("ripe", np.array([0.036, 0.0, 0.4])), 9: ("ripe", np.array([0.004, 0.0, 0.4])),
             4: ("unripe", np.array([0.001, 0.0, 0.4])), 1: ("ripe", np.array([0.1, 0.0, 0.4]))}  # fmt: skip
    assert associate([view0, view1], 0.015) == [{1: 1, 2: 2}, {7: 2, 9: 1, 4: 4, 1: 10}]


def test_fusing_by_centroid_finds_the_berries_that_other_views_numbered_anew(scenes, tmp_path):
    segment_folder(scenes / "frames", tmp_path / "seg")
    fuse_folder(tmp_path / "seg", tmp_path / "by-id", frames=scenes / "frames")
    for view in VIEWS[1:]:  # each further view's detector numbers its berries from 100
        path = tmp_path / "seg" / view / "instances.json"
        doc = json.loads(path.read_text())
        for item in doc["instances"] + doc["dropped"]:
            item["id"] += 100
        path.write_text(json.dumps(doc))
    fuse_folder(tmp_path / "seg", tmp_path / "by-centroid", FuseConfig(associate="centroid"), frames=scenes / "frames")
    by_id, by_centroid = (read_scene(tmp_path / name / SCENE).berries for name in ("by-id", "by-centroid"))
    in_view0 = {r.id for r in read_instances(tmp_path / "seg" / SCENE / "instances.json").instances}
    assert len(by_id) == len(by_centroid)
    for berry in by_id:
        if berry.id in in_view0:
            assert np.array_equal(berry.points, next(b.points for b in by_centroid if b.id == berry.id)), berry.id
    assert sorted(len(b.points) for b in by_id) == sorted(len(b.points) for b in by_centroid)
