"""Grasp evaluation in the synthetic world: the cluster layout and the arm's mount, the world read
from truth and USD, the judge's leaves, stems and supports, reachability, repeatable and re-judged
runs, and bad scene files."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

coal = pytest.importorskip("coal")
pytest.importorskip("pxr")

from stbtools.cli.main import app
from stbtools.complete import CompleteConfig
from stbtools.errors import InputError
from stbtools.io.clouds import read_cloud
from stbtools.io.documents import as_json_value
from stbtools.io.scene import Berry, Scene
from stbtools.io.truth import read_synth_truth
from stbtools.pipeline import read_config
from stbtools.plan.evaluate import CAUSES, EvaluateConfig, evaluate_folder
from stbtools.plan.judge import judge_plan, rejudge_folder
from stbtools.plan.planner import PlanConfig, estimate_centre, make_robot, plan_scene
from stbtools.plan.reach import ReachConfig, reachable
from stbtools.plan.render import render_attempt
from stbtools.plan.robot import DEFAULT_CAMERA_TO_BASE, READY_Q
from stbtools.plan.world import Body, World, find_scenes, load_world, sense, volume_centroid
from stbtools.shapes import mesh_shape
from stbtools.synth.ellipsoids import D435I_COLOUR_640
from stbtools.synth.scene import SceneConfig, sample_scene
from stbtools.synth.usd import read_stage_parts
from stbtools.types import Ellipsoid, Mesh, Support

runner = CliRunner()
SMALL = [
    "--layout",
    "cluster",
    "--berries",
    "3",
    "4",
    "--leaves",
    "1",
    "2",
    "--distance-m",
    "0.3",
    "0.34",
    "--unripe-fraction",
    "0.3",
]
FAST = EvaluateConfig(
    conditions="partial,completed,oracle",
    complete=CompleteConfig("ellipsoid"),
    reach=ReachConfig(reach_samples=60, reach_path_iterations=2000),
)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("world") / "scenes"
    result = runner.invoke(app, ["synth", "scenes", str(out), "--count", "2", "--seed", "3", *SMALL])
    assert result.exit_code == 0, result.output
    return out


def test_cluster_layout_is_dense_and_places_the_arm():
    config = SceneConfig(layout="cluster", berries=(6, 6), cluster_gap_m=(0.002, 0.006))
    scene = sample_scene(11, config)
    shapes = [mesh_shape(b.template) for b in scene.berries]
    gaps = []
    for i, (a, pa) in enumerate(zip(shapes, scene.berries)):
        nearest = min(
            coal.distance(a, coal.Transform3s(pa.pose[:3, :3], pa.pose[:3, 3]), b,
                          coal.Transform3s(pb.pose[:3, :3], pb.pose[:3, 3]), coal.DistanceRequest(), coal.DistanceResult())
            for j, (b, pb) in enumerate(zip(shapes, scene.berries)) if j != i
        )  # fmt: skip
        gaps.append(nearest)
    assert min(gaps) >= 0.002 - 1e-4 and max(gaps) <= 0.006 + 1e-3  # every berry beside another, none touching
    # The arm's base: level, 0.3 m under and 0.2 m behind the camera, the ground never above it.
    base_from_camera = scene.camera_to_base
    camera = base_from_camera[:3, 3]
    assert np.isclose(camera[2], 0.3) and np.isclose(camera[0], 0.2) and abs(camera[1]) < 1e-9
    assert np.allclose(base_from_camera[:3, :3] @ [0, 0, 1], base_from_camera[:3, 2])  # camera z stays the view
    assert scene.supports[0] == Support("base plane", (0.0, 0.0, 1.0), 0.0) and scene.supports[1].offset <= 0
    assert scene.supports[0].depth(np.array([[0.3, 0.0, -0.052]]))[0] == pytest.approx(0.052)


def test_the_world_is_read_from_the_truth_and_the_stage_as_written(scenes):
    source = find_scenes(scenes)[0]
    truth = read_synth_truth(source.files[0])
    parts, mount, supports = read_stage_parts(source.files[1])
    assert np.allclose(mount, truth.camera_to_base) and supports == truth.supports
    world = load_world(source)
    for berry_id, pose in truth.poses.items():
        fruit = next(p for p in parts if p.kind == "berry" and p.berry == berry_id).mesh.vertices
        local = (fruit - pose[:3, 3]) @ pose[:3, :3]  # back in template coordinates
        assert np.allclose((local.min(0) + local.max(0)) / 2, 0, atol=1e-6)  # the pose's origin: the box's centre
        assert np.abs(np.linalg.norm(world.fruit[berry_id] - pose[:3, 3], axis=1)).max() < 0.03
        # The true centre is the fruit's volume centroid, which lies towards the wide shoulder.
        mesh = next(p for p in parts if p.kind == "berry" and p.berry == berry_id).mesh
        assert np.allclose(world.centres[berry_id], volume_centroid(mesh))
        assert 0.0005 < np.linalg.norm(world.centres[berry_id] - pose[:3, 3]) < 0.01
    kinds = {b.kind for b in world.bodies}
    assert {"berry", "calyx", "stem", "leaf", "background", "support"} <= kinds


def _lone_world(extra: list[Body]) -> World:
    berry = Ellipsoid(np.array([0.0, 0.0, 0.4]), np.full(3, 0.015), np.eye(3), "ripe")
    pose = np.eye(4)
    pose[:3, 3] = DEFAULT_CAMERA_TO_BASE[:3, :3] @ berry.centre_m + DEFAULT_CAMERA_TO_BASE[:3, 3]
    bodies = (Body("berry 1", "berry", 1, coal.Ellipsoid(*berry.semi_axes_m), pose), *extra)
    return World("lone", D435I_COLOUR_640, DEFAULT_CAMERA_TO_BASE, {1: "ripe"}, {1: berry.centre_m},
                 {1: berry.surface_points(3000)}, bodies, ())  # fmt: skip


def test_judge_tells_berries_from_leaves_and_supports():
    world = _lone_world([])
    scene = Scene([Berry(1, "ripe", world.fruit[1])], DEFAULT_CAMERA_TO_BASE, np.empty((0, 3)))
    config = PlanConfig()
    robot = make_robot(scene, config)
    plan = plan_scene(scene, config, robot)
    assert plan.trajectory is not None, plan.reason
    doc = plan.document(robot)
    clean = judge_plan(doc, world)
    assert clean.success and not clean.hit and not clean.plant_contact and clean.cause == ""
    tcp = robot.tcp_pose(plan.trajectory[-1])
    in_the_way = np.eye(4)
    in_the_way[:3, 3] = tcp[:3, 3] - 0.06 * tcp[:3, 0]  # behind the jaws, where the palm passes
    box = coal.Box(0.01, 0.01, 0.01)
    leaf = judge_plan(doc, _lone_world([Body("leaf 1", "leaf", 0, box, in_the_way)]))
    assert leaf.plant_contact and leaf.plant_parts == ("leaf 1",) and not leaf.hit and leaf.success
    berry = judge_plan(doc, _lone_world([Body("berry 2", "berry", 2, box, in_the_way)]))
    assert berry.hit and berry.hit_ids == (2,) and not berry.plant_contact
    wall = judge_plan(doc, _lone_world([Body("background 1", "background", 0, box, in_the_way)]))
    assert wall.supports == ("background 1",) and not wall.success and wall.cause == "support_contact"
    # A trajectory that puts a finger 52 mm below the base plane touches it; the base link resting on it does not.
    low = replace(doc, trajectory_rad=[list(READY_Q), [0.0, 2.6, -0.6, -1.2, 0.0, 0.0]], pregrasp_index=1, jaws=None)
    floor = _lone_world(
        [Body("support base plane", "support", 0, coal.Halfspace(np.array([0.0, 0.0, 1.0]), 0.0), np.eye(4))]
    )
    fingertip = robot.tcp_pose(np.array(low.trajectory_rad[1]))[2, 3]
    assert fingertip < -0.03
    assert judge_plan(low, floor).supports == ("support base plane",)
    assert judge_plan(doc, floor).supports == ()


def test_the_volume_centroid_of_a_pyramid_is_a_quarter_up():
    # A square pyramid 0.04 m high: the solid's centroid 0.01 m above the base, where the vertices'
    # mean (0.008 m) and the bounding box's centre (0.02 m) are not.
    vertices = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0], [0, 0, 4]]) * 0.01
    faces = np.array([[0, 2, 1], [0, 3, 2], [0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
    moved = np.array([0.1, -0.2, 0.3])
    assert np.allclose(volume_centroid(Mesh(vertices + moved, faces)), moved + [0, 0, 0.01], atol=1e-12)
    with pytest.raises(InputError, match="bounds no volume"):
        volume_centroid(Mesh(vertices, faces[:, ::-1]))  # turned inside out


def test_reachability_on_true_geometry():
    world = _lone_world([])
    assert reachable(world, 1, PlanConfig(), ReachConfig(reach_samples=50)).reachable
    far = replace(world, centres={1: np.array([0.0, 0.0, 1.2])}, fruit={1: world.fruit[1] + [0, 0, 0.8]})
    verdict = reachable(far, 1)
    assert not verdict.reachable and "beyond reach" in verdict.reason and verdict.tried == 0


def test_a_cap_centre_lies_a_radius_behind_its_centroid():
    sphere = Ellipsoid(np.array([0.5, 0.0, 0.3]), np.full(3, 0.016), np.eye(3), "ripe").surface_points(4000)
    camera = np.array([0.0, 0.0, 0.3])
    cap = sphere[sphere[:, 0] < 0.5 - 0.004]  # the side the camera sees, rim cut off
    centroid_error = np.linalg.norm(cap.mean(axis=0) - [0.5, 0, 0.3])
    estimate = estimate_centre(cap, camera, PlanConfig(centre="cap", cap_depth=0.75))
    assert centroid_error > 0.008 and np.linalg.norm(estimate - [0.5, 0, 0.3]) < 0.003


def test_evaluation_is_repeatable_rejudged_and_drawn(scenes, tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    evaluate_folder(scenes, one, FAST)
    config = tmp_path / "run.toml"
    config.write_text('[complete]\nmethod = "ellipsoid"\n')
    result = runner.invoke(app, ["evaluate", str(scenes), str(two), "--config", str(config),
                                 "--conditions", "partial,completed,oracle",
                                 "--reach-samples", "60", "--reach-path-iterations", "2000", "--workers", "2"])  # fmt: skip
    assert result.exit_code == 0, result.output
    files = sorted(
        p.relative_to(one) for p in one.rglob("*") if p.is_file() and p.name not in ("manifest.json", "batch-log.jsonl")
    )
    assert files == sorted(
        p.relative_to(two) for p in two.rglob("*") if p.is_file() and p.name not in ("manifest.json", "batch-log.jsonl")
    )
    for name in files:  # trajectories, verdicts and counts; the timings are in the batch log
        assert (one / name).read_bytes() == (two / name).read_bytes(), name
    summary = json.loads((one / "summary.json").read_text())
    rows = summary["conditions"]
    assert set(rows) == {"partial", "completed", "oracle"} and summary["scenes"] == 2
    for row in rows.values():
        assert row["detections"] > 0 and sum(row["failures"].values()) == row["detections"] - row["successes"]
        assert row["clean_successes"] == row["clean_successes_of_reachable"]  # no plan disproves the reachable set
        assert set(row["failures"]) == set(CAUSES) and row["reachable"] == rows["oracle"]["reachable"]
    # Every attempt's plan is on disk, and judged again from it alone, it gets the same verdict.
    verdicts = rejudge_folder(one, scenes)
    planned = 0
    for scene in ("000000", "000001"):
        for condition, attempts in json.loads((one / f"{scene}.json").read_text())["conditions"].items():
            for attempt in attempts:
                assert (one / scene / condition / f"{attempt['target_id']:03d}" / "plan.json").exists()
                if attempt["planned"]:
                    planned += 1
                    record = as_json_value(verdicts[(scene, condition, attempt["target_id"])])
                    assert {k: attempt[k] for k in record} == record
    assert planned == len(verdicts) > 0
    # The picture of an attempt that hit a berry where one did (else the first): its legend names
    # what is drawn, its title the attempt and its verdict, and it is large enough to read.
    scene, condition, target = min(verdicts, key=lambda key: (not verdicts[key].hit_ids, key))
    verdict = verdicts[(scene, condition, target)]
    picture = tmp_path / "attempt.png"
    figure = render_attempt(one / scene / condition / f"{target:03d}" / "plan.json", scenes, picture)
    legend = [t.get_text() for t in figure.legends[0].get_texts()]
    assert legend[0] == f"target berry {target} (truth)"
    assert {"other berries (truth)", "arm at the grasp", "gripper at the grasp", "TCP path"} <= set(legend)
    assert "leaves and stems (truth)" in legend  # SMALL places a leaf or two
    hits = ", ".join(map(str, sorted(verdict.hit_ids)))
    assert ("berries hit (truth): " + hits in legend) == bool(verdict.hit_ids)
    title = figure.get_suptitle()
    assert title.startswith(f"scene {scene} · condition {condition} · target berry {target}: ")
    assert title.split(": ", 1)[1].startswith("success" if verdict.success else "failed (")
    assert (f"hit berr{'y' if len(verdict.hit_ids) == 1 else 'ies'} {hits}" in title) == bool(hits)
    texts = [t for t in figure.findobj(pytest.importorskip("matplotlib.text").Text) if t.get_visible() and t.get_text()]
    assert min(t.get_fontsize() for t in texts) >= 10
    header = picture.read_bytes()[:24]
    assert header[:8] == b"\x89PNG\r\n\x1a\n" and int.from_bytes(header[16:20], "big") >= 1000  # IHDR width


def _written(folder: Path, items: list[dict]) -> dict[int, bytes]:
    """The float32 xyz bytes of each listed cloud, by id."""
    return {i["id"]: read_cloud(folder / i["cloud"]).points.astype(np.float32).tobytes() for i in items}


def _bytes(clouds: dict[int, np.ndarray]) -> dict[int, bytes]:
    return {i: points.astype(np.float32).tobytes() for i, points in clouds.items()}


def test_run_and_evaluate_perceive_the_same_berries_and_scene_cloud(scenes, tmp_path):
    """One perception path: with one config file, what evaluate senses of each scene is, byte for
    byte, what run wrote of its frame (berries, berries seen but not measured, the scene cloud),
    and the file's [segment] settings reach both."""
    config = tmp_path / "run.toml"
    config.write_text(
        "[segment]\nmad_factor = 2.5\nscene_crop_m = 0.1\n[segment.denoise]\nmedian_kernel_px = 3\n"
        '[complete]\nmethod = "ellipsoid"\n'
    )
    result = runner.invoke(app, ["run", str(scenes / "frames"), str(tmp_path / "run"), "--config", str(config)])
    assert result.exit_code == 0, result.output
    segment = read_config(config).segment
    rests = 0
    for source in find_scenes(scenes):
        world = load_world(source)
        capture = sense(source, world, segment)
        folder = tmp_path / "run" / "segmented" / source.name
        doc = json.loads((folder / "instances.json").read_text())

        assert _written(folder, doc["instances"]) == _bytes(capture.visible) and capture.visible
        assert _written(folder, [d for d in doc["dropped"] if "cloud" in d]) == _bytes(capture.undetected)
        if len(capture.rest):
            rests += 1
            scene_cloud = read_cloud(folder / doc["scene_cloud"]).points
            assert scene_cloud.astype(np.float32).tobytes() == capture.rest.astype(np.float32).tobytes()
        # The published defaults perceive another scene: the file's settings were used.
        assert _bytes(sense(source, world).visible) != _bytes(capture.visible)
    assert rests == 2  # both scenes have leaves near their berries


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda root: (root / "truth" / "000001.json").unlink(), "truth/000001.json: no such file"),
        (lambda root: _edit(root, lambda t: t | {"camera_to_base": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}),
         "camera_to_base is not a rigid transform"),
        (lambda root: _edit(root, lambda t: t | {"berries": [b | {"pose": [[float("nan")] * 4] * 4} for b in t["berries"]]}),
         "NaN is not a JSON number"),
        (lambda root: _edit(root, lambda t: t | {"berries": [b | {"label": "unripe"} for b in t["berries"]]}),
         "no ripe berry in the scene"),
    ],
)  # fmt: skip
def test_a_bad_scene_file_is_one_line_and_the_batch_goes_on(scenes, tmp_path, damage, message):
    root = tmp_path / "scenes"
    shutil.copytree(scenes, root)
    damage(root)
    quick = replace(FAST, conditions="oracle", reach=ReachConfig(reach_samples=5, reach_path_iterations=10))
    outcomes = evaluate_folder(root, tmp_path / "out", quick).outcomes
    assert [o.status for o in outcomes] == ["done", "failed"]
    assert message in outcomes[1].message and "\n" not in outcomes[1].message and "000001" in outcomes[1].message
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["scenes"] == 1 and summary["failed"][0]["scene"] == "000001"


def _edit(root: Path, change) -> None:
    path = root / "truth" / "000001.json"
    path.write_text(json.dumps(change(json.loads(path.read_text())), allow_nan=True))


def test_evaluation_refuses_wall_clock_limits():
    from stbtools.errors import ConfigError

    with pytest.raises(ConfigError, match="without wall-clock limits"):
        EvaluateConfig(plan=PlanConfig(path_time_s=0.5))
    assert PlanConfig().repeatable and not PlanConfig(ik_time_s=0.05).repeatable
    with pytest.raises(ConfigError, match="unknown condition 'sigma'"):
        EvaluateConfig(conditions="oracle,sigma")
