"""The plan stage: target choice, occupancy map, paths around obstacles, and every 'no plan' reason."""

from __future__ import annotations

import json

import numpy as np
import pytest

coal = pytest.importorskip("coal")
pytest.importorskip("ompl")

from stbtools.errors import InputError
from stbtools.io.clouds import write_ply
from stbtools.io.scene import Berry, Scene, read_scene
from stbtools.plan.collision import CollisionChecker, Obstacle, densify
from stbtools.plan.occupancy import build_occupancy, load_occupancy
from stbtools.plan.planner import PlanConfig, make_robot, plan_scene
from stbtools.plan.robot import DEFAULT_CAMERA_TO_BASE, READY_Q, Z1
from stbtools.plan.rrt import rrt_connect, shortcut
from stbtools.plan.target import select_target
from stbtools.segment import Segmentation, write_segmentation
from stbtools.synth.ellipsoids import Ellipsoid
from stbtools.types import Cloud, Instance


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
    assert result.to_dict(make_robot(scene, PlanConfig()))["status"] == "no_plan"


def test_a_cloud_outside_the_scene_folder_is_read_only_when_allowed(tmp_path):
    from stbtools.io.paths import outside_reads

    write_ply(tmp_path / "a.ply", Cloud(_sphere_points((0, 0, 0.4))))
    (tmp_path / "scene").mkdir()
    (tmp_path / "scene" / "scene.json").write_text('{"instances": [{"id": 1, "label": "ripe", "cloud": "../a.ply"}]}')
    with pytest.raises(InputError, match="pass --allow-outside"):
        read_scene(tmp_path / "scene")
    with outside_reads(True):
        assert len(read_scene(tmp_path / "scene").berries[0].points) == 600
