"""The offline grasp evaluation (judged on true geometry) and the `plan` command group."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from typer.testing import CliRunner

pytest.importorskip("coal")
pytest.importorskip("pinocchio")

from stbtools.cli.main import app
from stbtools.complete import CompleteConfig, complete_with_sigma, make_completer
from stbtools.errors import ConfigError, InputError
from stbtools.io.documents import Attempt, JawPhase, Judgement, ReachRecord, SceneEvaluation
from stbtools.io.scene import Berry
from stbtools.io.truth import TruthScene
from stbtools.plan.evaluate import (
    CONDITIONS,
    EvaluateConfig,
    _add_witnesses,
    completions,
    condition_scene,
    summarise_attempts,
)
from stbtools.plan.judge import judge_plan
from stbtools.plan.planner import PlanConfig, make_robot, plan_scene, sigma_inflated
from stbtools.plan.robot import DEFAULT_CAMERA_TO_BASE
from stbtools.plan.world import Capture, cluster_world
from stbtools.segment import kept_cloud, perceive
from stbtools.synth.ellipsoid_scenes import cluster_scene, sensed_view, visible_points
from stbtools.synth.ellipsoids import D435I_COLOUR_640
from stbtools.types import Ellipsoid

runner = CliRunner()


def _berry(centre, kind, radius=0.015):
    return Ellipsoid(np.asarray(centre, float), np.full(3, radius), np.eye(3), kind)


def test_partial_clouds_see_only_the_front_and_the_oracle_everything():
    truth = TruthScene(
        "t",
        [_berry((0, 0, 0.4), "ripe"), _berry((0, 0, 0.45), "unripe")],
        [1, 2],
        D435I_COLOUR_640,
        DEFAULT_CAMERA_TO_BASE,
    )
    visible = visible_points(truth, 30)
    assert list(visible) == [1]  # the berry behind is hidden entirely: not detected
    assert visible[1][:, 2].max() <= 0.4 + 1e-9  # only the near half of a sphere at z 0.4 is seen
    assert np.allclose(truth.berries[0].surface_distance(visible[1]), 0, atol=5e-4)
    world, capture = cluster_world(truth), Capture(visible, np.empty((0, 3)))
    assert [b.id for b in condition_scene(world, capture, "partial").berries] == [1]
    assert [b.id for b in condition_scene(world, capture, "partial_centred").berries] == [1]
    assert [b.id for b in condition_scene(world, capture, "oracle").berries] == [1, 2]
    # A berry seen without a detection (its few points under a mask) stays an obstacle, never in the oracle twice.
    seen = Capture(visible, np.empty((0, 3)), {2: truth.berries[1].surface_points(20)})
    for condition in ("partial", "partial_centred"):
        assert [(b.id, len(b.points)) for b in condition_scene(world, seen, condition).berries][1] == (2, 20)
    assert [b.id for b in condition_scene(world, seen, "oracle").berries] == [1, 2]


def _sensed(truth: TruthScene) -> dict[int, np.ndarray]:
    return {b.id: kept_cloud(b).points for b in perceive(*sensed_view(truth)).instances}


def test_sensed_partials_are_noisy_rimless_and_seeded():
    truth = cluster_scene(3, "c3")
    exact, sensed = visible_points(truth, 30), _sensed(truth)
    assert set(sensed) <= set(exact) and sensed
    for berry_id, points in sensed.items():
        distance = np.abs(truth.berries[truth.ids.index(berry_id)].surface_distance(points))
        assert 0.5 * len(exact[berry_id]) < len(points) < len(exact[berry_id])  # the rim is filtered away
        assert 1e-4 < np.median(distance) < 5e-4 and np.percentile(distance, 99) < 2e-3  # D435i noise, no outliers
    again = _sensed(truth)
    assert all(np.array_equal(sensed[i], again[i]) for i in sensed)


def test_completed_condition_completes_the_detected_partials():
    truth = TruthScene(
        "t",
        [_berry((0, 0, 0.4), "ripe"), _berry((0.04, 0, 0.4), "ripe")],
        [1, 2],
        D435I_COLOUR_640,
        DEFAULT_CAMERA_TO_BASE,
    )
    visible = visible_points(truth, 30)
    completer = make_completer(CompleteConfig("ellipsoid"))
    world = cluster_world(truth)
    capture = Capture(visible, np.empty((0, 3)))
    scene = condition_scene(world, capture, "completed", completions(world, capture, completer=completer))
    for berry, sphere in zip(scene.berries, truth.berries):
        # The completed cloud closes the berry: its far side is there, and its centroid is the true centre.
        assert berry.points[:, 2].max() > sphere.centre_m[2] + 0.01
        assert np.linalg.norm(berry.points.mean(axis=0) - sphere.centre_m) < 0.002
    # A berry the completer cannot take (a handful of points) keeps what was seen.
    few = Capture({1: visible[1][:5]}, np.empty((0, 3)))
    kept = condition_scene(world, few, "completed", completions(world, few, completer=completer)).berries[0]
    assert np.array_equal(kept.points, few.visible[1]) and kept.sigma_mm is None


def test_completed_sigma_keeps_the_sigma_that_completed_drops_and_needs_one():
    truth = TruthScene("t", [_berry((0, 0, 0.4), "ripe")], [1], D435I_COLOUR_640, DEFAULT_CAMERA_TO_BASE)
    world = cluster_world(truth)
    capture = Capture(visible_points(truth, 30), np.empty((0, 3)))
    sure = {1: Berry(1, "ripe", world.fruit[1], np.full(len(world.fruit[1]), 1.2))}
    assert condition_scene(world, capture, "completed", sure).berries[0].sigma_mm is None
    assert np.allclose(condition_scene(world, capture, "completed_sigma", sure).berries[0].sigma_mm, 1.2)
    geometric = completions(world, capture, completer=make_completer(CompleteConfig("ellipsoid")))
    with pytest.raises(ConfigError, match="completed_sigma condition needs completions with per-point sigma"):
        condition_scene(world, capture, "completed_sigma", geometric)
    with pytest.raises(ConfigError, match="completion method ellipsoid does not give"):
        EvaluateConfig(conditions="completed_sigma", complete=CompleteConfig("ellipsoid"))
    # By default every condition but completed_unknown (named to run), completed_sigma where the
    # completion gives sigma.
    assert EvaluateConfig().condition_names == tuple(c for c in CONDITIONS if c != "completed_unknown")
    assert "completed_sigma" not in EvaluateConfig(complete=CompleteConfig("ellipsoid")).condition_names


def test_completed_sigma_grows_each_point_of_the_default_completion_by_its_own_sigma():
    """The default completion's sigma is per point (residual_point), completed_sigma keeps it point by
    point, and the planner pushes each point out by sigma_k times its own sigma."""
    truth = TruthScene("t", [_berry((0, 0, 0.4), "ripe")], [1], D435I_COLOUR_640, DEFAULT_CAMERA_TO_BASE)
    world = cluster_world(truth)
    capture = Capture(visible_points(truth, 30), np.empty((0, 3)))
    completer = make_completer(CompleteConfig())
    (berry,) = condition_scene(
        world, capture, "completed_sigma", completions(world, capture, completer=completer)
    ).berries
    ((points, sigma),) = complete_with_sigma(completer, [capture.visible[1]])
    assert np.array_equal(berry.points, points) and np.array_equal(berry.sigma_mm, sigma)
    assert np.ptp(sigma) > 0.1 * sigma.mean()  # not one value per berry
    moved_mm = np.linalg.norm(sigma_inflated(berry.points, berry.sigma_mm, 2.0) - points, axis=1) * 1000
    np.testing.assert_allclose(moved_mm, 2.0 * sigma)


def _lone_berry_plan():
    """A lone ripe berry 0.4 m ahead, planned on its oracle cloud: (truth, robot, plan, its plan.json record)."""
    lone = TruthScene("lone", [_berry((0, 0, 0.4), "ripe")], [1], D435I_COLOUR_640, DEFAULT_CAMERA_TO_BASE)
    scene = condition_scene(cluster_world(lone), Capture(visible_points(lone, 30), np.empty((0, 3))), "oracle")
    robot = make_robot(scene, PlanConfig())
    plan = plan_scene(scene, PlanConfig(), robot)
    assert plan.trajectory is not None, plan.reason
    return lone, robot, plan, plan.document(robot)


def judge(truth, doc):
    return judge_plan(doc, cluster_world(truth))


def test_judge_calls_a_hit_and_a_success_on_true_geometry():
    # Plan on the oracle of a lone berry, then judge it against a truth with a berry put in the palm's way.
    lone, robot, plan, doc = _lone_berry_plan()
    clean = judge(lone, doc)
    assert clean.success and not clean.hit and clean.centre_offset_m < 1e-3
    tcp = robot.tcp_pose(plan.trajectory[-1])
    palm = tcp[:3, 3] - 0.06 * tcp[:3, 0]  # behind the jaws, on the path in
    palm_camera = np.linalg.inv(DEFAULT_CAMERA_TO_BASE) @ np.append(palm, 1.0)
    crowded = TruthScene(
        "crowded",
        [lone.berries[0], _berry(palm_camera[:3], "unripe", 0.01)],
        [1, 2],
        D435I_COLOUR_640,
        DEFAULT_CAMERA_TO_BASE,
    )
    verdict = judge(crowded, doc)
    assert verdict.hit and verdict.hit_ids == (2,) and verdict.success
    # The planner aimed 2 cm short of the true centre: not a success.
    shifted = TruthScene("shifted", [_berry((0, 0, 0.42), "ripe")], [1], D435I_COLOUR_640, DEFAULT_CAMERA_TO_BASE)
    assert not judge(shifted, doc).success and judge(shifted, doc).cause == "off_centre"


def test_closing_jaws_squeeze_a_neighbour_between_them():
    # A small berry between the open fingers, beyond the target: clear on the way in, caught as they close.
    lone, robot, plan, doc = _lone_berry_plan()
    tcp = robot.tcp_pose(plan.trajectory[-1])
    inside = tcp[:3, 3] + 0.022 * tcp[:3, 0] + (plan.grasp.opening_m / 2 - 0.004) * tcp[:3, 1]
    between = (np.linalg.inv(DEFAULT_CAMERA_TO_BASE) @ np.append(inside, 1.0))[:3]
    truth = TruthScene(
        "between", [lone.berries[0], _berry(between, "unripe", 0.003)], [1, 2], D435I_COLOUR_640, DEFAULT_CAMERA_TO_BASE
    )
    verdict = judge(truth, doc)
    assert verdict.hit and verdict.hit_closing and verdict.hit_ids == (2,) and verdict.success
    # The same berry just outside the closed jaws' reach (tip 25 mm beyond the TCP) is not hit.
    beyond = (np.linalg.inv(DEFAULT_CAMERA_TO_BASE) @ np.append(inside + 0.01 * tcp[:3, 0], 1.0))[:3]
    clear = TruthScene(
        "beyond", [lone.berries[0], _berry(beyond, "unripe", 0.003)], [1, 2], D435I_COLOUR_640, DEFAULT_CAMERA_TO_BASE
    )
    assert not judge(clear, doc).hit


def test_plan_records_the_jaw_schedule_the_judge_checks():
    # A small berry 36.5 mm beside the TCP: clear of a finger at the grasp's opening (40 mm: the
    # finger spans 20 to 28 mm), inside one at the gripper's widest (65 mm: 32.5 to 40.5 mm).
    lone, robot, plan, doc = _lone_berry_plan()
    opening = doc.grasp.opening_m
    assert abs(opening - 0.04) < 1e-4
    last = len(plan.trajectory) - 1
    assert [(p.phase, p.first_row, p.last_row, p.opening_from_m, p.opening_to_m) for p in doc.jaws] == [
        ("transit", 0, plan.pregrasp_index, opening, opening),
        ("pregrasp", plan.pregrasp_index, plan.pregrasp_index, opening, opening),
        ("approach", plan.pregrasp_index, last, opening, opening),
        ("closing", last, last, opening, doc.grasp.berry_width_m),
    ]
    tcp = robot.tcp_pose(plan.trajectory[-1])
    beside = (np.linalg.inv(DEFAULT_CAMERA_TO_BASE) @ np.append(tcp[:3, 3] + 0.0365 * tcp[:3, 1], 1.0))[:3]
    truth = TruthScene(
        "beside", [lone.berries[0], _berry(beside, "unripe", 0.002)], [1, 2], D435I_COLOUR_640, DEFAULT_CAMERA_TO_BASE
    )
    assert not judge(truth, doc).hit  # as planned
    assert not judge(truth, replace(doc, jaws=None)).hit  # a plan.json without a schedule: the same one
    wide = [replace(p, opening_from_m=0.065, opening_to_m=0.065) if p.phase == "approach" else p for p in doc.jaws]
    verdict = judge(truth, replace(doc, jaws=wide))
    assert verdict.hit and verdict.hit_ids == (2,) and not verdict.hit_closing
    for bad, message in (
        ([JawPhase("approach", 0, last, 0.04, 0.03)], "moves the arm and the jaws at once"),
        ([JawPhase("transit", 0, last + 1, 0.04, 0.04)], "not a phase of this trajectory"),
        ([JawPhase("transit", 0, last, 0.08, 0.08)], "openings outside"),
    ):
        with pytest.raises(InputError, match=message):
            judge(truth, replace(doc, jaws=bad))


def test_a_clean_success_marks_a_missed_detection_reachable():
    def attempt(target, success, hit):
        verdict = Judgement(hit, (3,) if hit else (), (), False, False, (), (), "", 0.0, success, "")
        return Attempt(target, False, True, "", "", False, 0, verdict)

    record = SceneEvaluation(
        "s", 3, 3, 0,
        {"1": ReachRecord(False, "missed", 5), "2": ReachRecord(False, "missed", 5), "4": ReachRecord(True, "", 1, "search")},
        {"partial": [attempt(1, True, True), attempt(2, True, False)], "oracle": [attempt(1, True, False)]},
        {},
    )  # fmt: skip
    _add_witnesses(record)
    # Berry 1 succeeded with a hit under partial (no witness), cleanly under the oracle: its witness.
    assert record.reachable["1"] == ReachRecord(True, "missed", 5, "witness: oracle")
    assert record.reachable["2"].by == "witness: partial" and record.reachable["4"].by == "search"
    assert all(a.reachable for rows in record.conditions.values() for a in rows)


def test_rates_follow_the_design_definitions():
    scenes = [
        {
            "conditions": {
                "partial": [
                    {"planned": True, "success": True, "hit": False},
                    {"planned": True, "success": False, "hit": True},
                    {"planned": False},
                    {"planned": True, "success": True, "hit": True},
                ]
            }
        }
    ]
    row = summarise_attempts(scenes, ("partial",))["partial"]
    assert (row["detections"], row["attempts"], row["successes"], row["hits"]) == (4, 3, 2, 2)
    assert row["failures"]["unknown"] == 2 and row["reachable"] == 0  # records without a cause or reach
    assert row["rho_a"] == 0.75 and row["rho_s"] == 0.5 and row["rho_s_over_rho_a"] == round(2 / 3, 6)
    assert row["rho_h"] == round(2 / 3, 6)
    # A clean success hits no berry: one of the two successes.
    assert row["clean_successes"] == 1 and row["rho_s_clean"] == 0.25 and row["clean_successes_of_reachable"] == 0


def test_clusters_are_dense_and_seeded():
    a, b = cluster_scene(5), cluster_scene(5)
    assert all(np.array_equal(x.centre_m, y.centre_m) for x, y in zip(a.berries, b.berries))
    centres = np.array([x.centre_m for x in a.berries])
    gaps = np.linalg.norm(centres[:, None] - centres[None], axis=2) + np.eye(len(centres))
    assert gaps.min(axis=1).max() < 0.035 + 0.035 + 0.02  # every berry has a close neighbour


def test_cli_clusters_plan_and_evaluate(tmp_path):
    scenes = tmp_path / "scenes"
    result = runner.invoke(app, ["synth", "clusters", str(scenes), "--count", "2", "--seed", "1"])
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["plan", str(scenes / "cluster_000"), str(tmp_path / "plan")])
    assert result.exit_code == 0, result.output
    doc = json.loads((tmp_path / "plan" / "plan.json").read_text())
    assert doc["status"] in ("planned", "no_plan") and doc["collision_checks"] > 0
    assert (doc["status"] == "planned") == (doc["reason"] == "") and (tmp_path / "plan" / "occupancy.npz").exists()
    page = (tmp_path / "plan" / "plan.html").read_text()  # the plan's 3-D view, plotly.js inside it
    assert '"name":"map: other berries"' in page and "<script src=" not in page
    assert ('"name":"TCP path"' in page) == ('"name":"arm and gripper"' in page) == (doc["status"] == "planned")
    result = runner.invoke(app, ["plan", str(scenes / "cluster_000"), str(tmp_path / "bare"), "--no-html"])
    assert result.exit_code == 0 and not (tmp_path / "bare" / "plan.html").exists()
    result = runner.invoke(app, ["evaluate", str(scenes), str(tmp_path / "eval"), "--reach-samples", "50"])
    assert result.exit_code == 0, result.output
    summary = json.loads((tmp_path / "eval" / "summary.json").read_text())
    assert set(summary["conditions"]) == set(CONDITIONS) - {"completed_unknown"} and summary["scenes"] == 2
    rows = summary["conditions"]
    assert rows["oracle"]["detections"] == rows["completed"]["detections"] == rows["partial"]["detections"] > 0
    assert rows["completed_sigma"]["detections"] == rows["completed"]["detections"]
    assert rows["completed_sigma"]["first_picks"] == 2
    for row in rows.values():  # a clean success is reachable, by the search or as its own witness
        assert row["clean_successes"] == row["clean_successes_of_reachable"] <= row["successes"]
        assert row["reachable_by_search"] <= row["reachable"]
    assert f"clean (no berry hit) {rows['oracle']['clean_successes']}/{rows['oracle']['detections']} (" in result.output
    paired = summary["comparison"]["paired_completed"]
    assert (
        f"completed against {paired['partial']} on the same {rows['completed']['detections']} detections: clean"
        f" successes under it alone {paired['clean']['completed_only']}" in " ".join(result.output.split())
    )


def test_cli_bad_scene_is_one_clear_line(tmp_path):
    (tmp_path / "scene.json").write_text("{broken")
    result = runner.invoke(app, ["plan", str(tmp_path / "scene.json"), str(tmp_path / "out")])
    assert result.exit_code == 2
    assert f"error: {tmp_path / 'scene.json'}: malformed JSON" in result.output
    empty = tmp_path / "empty"
    empty.mkdir()
    result = runner.invoke(app, ["plan", str(empty), str(tmp_path / "out2")])
    assert result.exit_code == 2 and "no scene.json or instances.json in the folder or its subfolders" in result.output
