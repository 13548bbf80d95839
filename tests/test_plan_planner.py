"""The plan stage: target choice, occupancy map, paths around obstacles, and every 'no plan' reason."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

coal = pytest.importorskip("coal")
pytest.importorskip("pinocchio")

from stbtools.errors import InputError
from stbtools.io.clouds import write_ply
from stbtools.io.scene import Berry, Scene, read_scene
from stbtools.plan.collision import CollisionChecker, Obstacle, densify
from stbtools.plan.occupancy import build_occupancy, load_occupancy
from stbtools.plan.planner import PlanConfig, choose_target, make_robot, plan_scene, sigma_inflated
from stbtools.plan.robot import DEFAULT_CAMERA_TO_BASE, READY_Q, Z1
from stbtools.plan.rrt import rrt_connect, shortcut
from stbtools.plan.target import select_target
from stbtools.segment import Segmentation, write_segmentation
from stbtools.types import Cloud, Ellipsoid, Instance


def _sphere_points(centre, radius=0.015, count=600) -> np.ndarray:
    return Ellipsoid(np.asarray(centre, float), np.full(3, radius), np.eye(3), "ripe").surface_points(count)


def _scene(berries) -> Scene:
    return Scene(
        [Berry(i + 1, label, _sphere_points(c)) for i, (c, label) in enumerate(berries)],
        DEFAULT_CAMERA_TO_BASE,
        np.empty((0, 3)),
    )


def test_nearest_ripe_is_chosen_and_unripe_never():
    centroids = np.array([[0.1, 0, 0], [0.3, 0, 0], [0.2, 0, 0], [0.05, 0, 0]])
    labels = ["ripe", "ripe", "ripe", "unripe"]
    assert select_target(labels, centroids, np.zeros(3)) == 0
    assert select_target(labels, centroids, np.array([0.26, 0, 0])) == 1
    assert select_target(["unripe", "ripe"], centroids[[3, 1]], np.zeros(3)) == 1  # nearer unripe skipped
    assert select_target(["unripe", "unripe"], centroids[:2], np.zeros(3)) is None


def test_the_surest_of_the_nearly_nearest_is_chosen():
    centroids = np.array([[0.10, 0, 0], [0.105, 0, 0], [0.20, 0, 0], [0.104, 0, 0]])
    labels = ["ripe", "ripe", "ripe", "ripe"]
    # Berries 0, 1 and 3 are within 20 mm of the nearest: the surest of them; the far, surest one never.
    assert select_target(labels, centroids, np.zeros(3), [3.0, 1.0, 0.5, 1.0], 0.02) == 3  # a tie: the nearer
    assert select_target(labels, centroids, np.zeros(3), [3.0, 1.0, 0.5, None], 0.02) == 1  # no sigma: last
    assert select_target(labels, centroids, np.zeros(3), [3.0, 1.0, 0.5, 1.0], 0.0) == 0  # no tolerance: nearest
    # In the plan stage: two ripe berries 6 mm apart in reach, the farther one completed more surely.
    mount = np.linalg.inv(DEFAULT_CAMERA_TO_BASE)
    ee = make_robot(_scene([]), PlanConfig()).tcp_pose(np.asarray(READY_Q))[:3, 3]
    near, far = ee + [0.12, 0.03, 0.0], ee + [0.12, -0.03, 0.006]
    clouds = [_sphere_points((mount @ np.append(c, 1))[:3]) for c in (near, far)]
    berries = [Berry(1, "ripe", clouds[0], np.full(600, 2.0)), Berry(2, "ripe", clouds[1], np.full(600, 1.0))]
    scene = Scene(berries, DEFAULT_CAMERA_TO_BASE, np.empty((0, 3)))
    robot = make_robot(scene, PlanConfig())
    assert choose_target(scene, PlanConfig(), robot) == 1
    assert choose_target(scene, PlanConfig(sure_tolerance_m=0.0), robot) == 0
    assert choose_target(Scene([replace(b, sigma_mm=None) for b in berries], DEFAULT_CAMERA_TO_BASE,
                               np.empty((0, 3))), PlanConfig(), robot) == 0  # fmt: skip
    assert choose_target(scene, PlanConfig(), robot, candidates={1}) == 0


def test_sigma_grows_a_cloud_about_its_centroid_and_the_map_with_it(tmp_path):
    centre = np.array([0.0, 0.0, 0.4])
    points = _sphere_points(centre)
    grown = sigma_inflated(points, np.full(len(points), 1.5), 2.0)  # 3 mm further out, every point
    assert np.allclose(np.linalg.norm(grown - points.mean(axis=0), axis=1),
                       np.linalg.norm(points - points.mean(axis=0), axis=1) + 0.003)  # fmt: skip
    assert np.allclose(grown.mean(axis=0), centre, atol=5e-4)
    assert sigma_inflated(points, None, 2.0) is points and sigma_inflated(points, np.ones(600), 0.0) is points
    # A neighbour with sigma enters the map 3 mm wider; the target's centre stays the centroid.
    target = Berry(1, "ripe", _sphere_points((0, 0.0, 0.4)))
    for sigma, radius in ((None, 0.015), (np.full(600, 1.5), 0.018)):
        scene = Scene([target, Berry(2, "unripe", _sphere_points((0.04, 0, 0.4)), sigma)], DEFAULT_CAMERA_TO_BASE,
                      np.empty((0, 3)))  # fmt: skip
        robot = make_robot(scene, PlanConfig())
        result = plan_scene(scene, PlanConfig(grasp_tries=1, orientation_samples=8), robot, target_id=1)
        voxels = (result.obstacles.berries + 0.5) * result.obstacles.voxel_size_m
        neighbour = robot.to_base(np.array([[0.04, 0, 0.4]]))[0]
        assert abs(np.linalg.norm(voxels - neighbour, axis=1).max() - radius) < 0.002
        assert np.allclose(result.centre, robot.to_base(target.points).mean(axis=0))
    # Read with its cloud: a PLY's sigma_mm is the berry's.
    write_ply(tmp_path / "a.ply", Cloud(points, sigma_mm=np.full(600, 1.5)))
    (tmp_path / "scene.json").write_text(json.dumps({"instances": [{"id": 4, "label": "ripe", "cloud": "a.ply"}]}))
    berry = read_scene(tmp_path).berries[0]
    assert berry.sigma_mm is not None and np.allclose(berry.sigma_mm, 1.5)


def test_occupancy_inflates_by_the_margin_and_round_trips(tmp_path):
    point = np.array([[0.0101, 0.0101, 0.0101]])  # inside voxel (2, 2, 2) of 4 mm
    bare = build_occupancy(point, 0.004, 0.0)
    assert bare.voxels.tolist() == [[2, 2, 2]]
    inflated = build_occupancy(point, 0.004, 0.004)  # centre distance <= 1 voxel: the 6-neighbourhood
    assert len(inflated.voxels) == 7 and inflated.observed == 1
    assert inflated.occupied(np.array([[0.0141, 0.0101, 0.0101], [0.0141, 0.0141, 0.0101]])).tolist() == [True, False]
    assert len(build_occupancy(point, 0.004, 0.008).voxels) == 33  # 1 + 6 + 12 + 8 + 6
    inflated.save(tmp_path / "map.npz")
    again = load_occupancy(tmp_path / "map.npz")
    assert np.array_equal(again.voxels, inflated.voxels) and again.margin_m == 0.004
    with pytest.raises(InputError, match="map.npz"):
        load_occupancy(tmp_path / "nothing" / "map.npz")


def test_occupancy_inflation_marks_the_voxels_of_a_dilation_by_the_ball():
    from scipy import ndimage

    rng = np.random.default_rng(0)
    for size, margin in [(0.002, 0.003), (0.001, 0.003), (0.002, 0.0075), (0.004, 0.012)]:
        points = rng.normal(0.05, 0.01, (500, 3))
        observed = build_occupancy(points, size, 0.0).voxels
        reach = int(margin / size + 1e-9)
        low = observed.min(axis=0) - reach
        grid = np.zeros(observed.max(axis=0) - low + reach + 1, bool)
        grid[tuple((observed - low).T)] = True
        offsets = np.arange(-reach, reach + 1)
        ball = offsets[:, None, None] ** 2 + offsets[None, :, None] ** 2 + offsets[None, None, :] ** 2
        expected = np.argwhere(ndimage.binary_dilation(grid, structure=ball <= (margin / size) ** 2 + 1e-9)) + low
        assert np.array_equal(build_occupancy(points, size, margin).voxels, expected)


def test_a_path_through_an_obstacle_is_refused_and_one_around_it_found_the_same_every_time():
    robot = Z1()
    qa, qb = np.array([-1.0, 1.0, -1.0, 0, 0, 0]), np.array([1.0, 1.0, -1.0, 0, 0, 0])
    wall = np.eye(4)
    wall[:3, 3] = robot.tcp_pose(np.array(READY_Q))[:3, 3]  # on the arc the TCP sweeps from qa to qb
    checker = CollisionChecker(robot, [Obstacle("wall", coal.Box(0.08, 0.08, 0.08), wall)])
    step = PlanConfig().resolution * float(np.linalg.norm(robot.upper - robot.lower))
    assert checker.is_valid(qa) and checker.is_valid(qb)
    assert not checker.motion_valid(qa, qb, step)

    def search(seed):
        rng = np.random.default_rng(seed)
        return rrt_connect(qa, qb, robot.lower, robot.upper, checker.is_valid,
                           lambda a, b: checker.motion_valid(a, b, step), rng, 3000)  # fmt: skip

    path = search(0)
    assert path is not None and len(path) > 2
    assert np.allclose(path[0], qa) and np.allclose(path[-1], qb)
    fresh = CollisionChecker(robot, [Obstacle("wall", coal.Box(0.08, 0.08, 0.08), wall)])
    assert all(fresh.is_valid(q) for q in densify(path, step / 2))
    # Seeded per call: the same seed gives the same path whatever was searched before.
    search(1)
    assert np.array_equal(search(0), path)
    short = shortcut(path, lambda a, b: checker.motion_valid(a, b, step))
    assert 2 < len(short) <= len(path) and np.array_equal(short[0], qa) and np.array_equal(short[-1], qb)
    assert all(fresh.is_valid(q) for q in densify(short, step / 2))
    # A budget too small to get round the wall finds nothing, and says so by returning None.
    assert rrt_connect(qa, qb, robot.lower, robot.upper, checker.is_valid,
                       lambda a, b: checker.motion_valid(a, b, step), np.random.default_rng(0), 1) is None  # fmt: skip


def test_plan_reaches_the_target_and_is_deterministic():
    scene = _scene([((0.0, 0.0, 0.40), "ripe"), ((0.06, 0.0, 0.40), "unripe"), ((-0.03, 0.05, 0.50), "ripe")])
    robot = make_robot(scene, PlanConfig())
    first = plan_scene(scene, PlanConfig(), robot)
    assert first.reason == "" and first.target_id == 1
    tcp = robot.tcp_pose(first.trajectory[-1])[:3, 3]
    assert np.linalg.norm(tcp - robot.to_base(scene.berries[0].points).mean(axis=0)) < 1e-3
    assert np.allclose(first.trajectory[0], READY_Q)
    assert first.checks > 0 and set(first.timings_s) >= {"target", "occupancy", "grasp", "ik", "total"}
    again = plan_scene(scene, PlanConfig(), robot)
    assert np.array_equal(first.trajectory, again.trajectory)


@pytest.mark.parametrize(
    ("berries", "config", "reason"),
    [
        ([((0, 0, 0.4), "unripe")], PlanConfig(), "no ripe berry in the scene"),
        (
            [((0, 0, 2.0), "ripe")],
            PlanConfig(grasp_tries=2),
            "berry 1: no grasp of 2 tried can be reached: grasp pose: no joint values",
        ),
        # An unripe berry where the gripper's palm starts.
        (
            [((0, 0.0, 0.4), "ripe"), ((0.0, -0.155, 0.228), "unripe")],
            PlanConfig(),
            "the start configuration is in collision",
        ),
        (
            [((0, 0, 0.4), "ripe")],
            PlanConfig(start_q=(3.0, 1.0, -1.0, 0, 0, 0)),
            "the start configuration is outside the joint limits",
        ),
    ],
)
def test_no_plan_says_why(berries, config, reason):
    result = plan_scene(_scene(berries), config)
    assert result.trajectory is None and result.reason.startswith(reason), result.reason


def test_scene_files_and_segment_output_are_read(tmp_path):
    write_ply(tmp_path / "a.ply", Cloud(_sphere_points((0, 0, 0.4))))
    (tmp_path / "scene.json").write_text(json.dumps({"instances": [{"id": 4, "label": "ripe", "cloud": "a.ply"}]}))
    scene = read_scene(tmp_path)
    assert [b.id for b in scene.berries] == [4] and scene.camera_to_base is None
    seg = Segmentation([Instance(2, "unripe", 0.9, None, cloud=Cloud(_sphere_points((0, 0, 0.4))))], [])
    write_segmentation(tmp_path / "seg", "000001", seg)
    assert read_scene(tmp_path / "seg" / "000001").berries[0].label == "unripe"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("{not json", "malformed JSON"),
        ('{"instances": [{"id": 1, "label": "ripe", "cloud": "../a.ply"}]}', "points outside its folder"),
        ('{"instances": [{"id": 1, "label": "ripe", "cloud": "/etc/passwd"}]}', "points outside its folder"),
        ('{"instances": [{"id": 1, "label": "ripe", "cloud": 7}]}', "must be a non-empty string"),
        ("[1, 2]", "not a scene"),
        ('{"instances": [{"id": 1, "cloud": "a.ply"}]}', "instance 0 has no label"),
        ('{"instances": [{"id": 1, "label": "green", "cloud": "a.ply"}]}', "instance 0 has label 'green'"),
        ('{"instances": [{"id": 1, "label": "ripe", "cloud": "missing.ply"}]}', "no such file"),
        ('{"instances": [{"id": 1, "label": "ripe", "cloud": "a.ply"}], "camera_to_base": [[1, 0], [0, 1]]}', "4x4"),
    ],
)
def test_bad_scene_files_fail_with_the_file_named(tmp_path, text, message):
    write_ply(tmp_path / "a.ply", Cloud(_sphere_points((0, 0, 0.4))))
    (tmp_path / "scene.json").write_text(text)
    with pytest.raises(InputError, match=message) as error:
        read_scene(tmp_path / "scene.json")
    assert str(tmp_path) in str(error.value)


def test_a_scene_without_berries_is_valid_and_gets_a_plan_saying_so(tmp_path):
    (tmp_path / "scene.json").write_text('{"instances": []}')
    scene = read_scene(tmp_path)
    assert scene.berries == []
    result = plan_scene(scene)
    assert result.trajectory is None and result.target_id is None
    assert result.reason == "no ripe berry in the scene"
    assert result.document(make_robot(scene, PlanConfig())).status == "no_plan"


def test_a_cloud_outside_the_scene_folder_is_read_only_when_allowed(tmp_path):
    from stbtools.io.paths import outside_reads

    write_ply(tmp_path / "a.ply", Cloud(_sphere_points((0, 0, 0.4))))
    (tmp_path / "scene").mkdir()
    (tmp_path / "scene" / "scene.json").write_text('{"instances": [{"id": 1, "label": "ripe", "cloud": "../a.ply"}]}')
    with pytest.raises(InputError, match="pass --allow-outside"):
        read_scene(tmp_path / "scene")
    with outside_reads(True):
        assert len(read_scene(tmp_path / "scene").berries[0].points) == 600


def test_a_second_search_with_more_orientations_finds_the_grasp_the_first_missed(tmp_path):
    from stbtools.plan.evaluate import condition_scene
    from stbtools.plan.world import find_scenes, load_world, sense
    from stbtools.synth.dataset import SynthConfig, synthesize_folder
    from stbtools.synth.scene import SceneConfig

    # Scene 2 of seed 1's dense trusses: berry 4 (its true centre, the oracle's cloud) is reached
    # at no grasp of the first 512 orientations' candidates, and at one of the second search's.
    synthesize_folder(tmp_path, SynthConfig(count=3, seed=1, scene=SceneConfig(layout="cluster", berries=(6, 8))))
    source = next(s for s in find_scenes(tmp_path) if s.name == "000002")
    world = load_world(source)
    scene = condition_scene(world, sense(source, world, views=1), "oracle")
    results = {}
    for retry in (0, 1536):
        config = PlanConfig(orientation_retry_samples=retry)
        results[retry] = plan_scene(scene, config, make_robot(scene, config), 4, world.supports, world.centre_base(4))
    assert results[0].trajectory is None and results[0].cause == "no_ik"
    assert results[1536].trajectory is not None and results[1536].cause == ""
    # A plan the first search finds (scene 0's berry 6) is the same with a second search allowed:
    # only the attempts that fail pay for it.
    source = next(s for s in find_scenes(tmp_path) if s.name == "000000")
    world = load_world(source)
    scene = condition_scene(world, sense(source, world, views=1), "oracle")
    plans = [plan_scene(scene, PlanConfig(orientation_retry_samples=r), make_robot(scene, PlanConfig()), 6,
                        world.supports, world.centre_base(6)) for r in (0, 1536)]  # fmt: skip
    assert plans[0].trajectory is not None and np.array_equal(plans[0].trajectory, plans[1].trajectory)
