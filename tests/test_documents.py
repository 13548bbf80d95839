"""Every stage document of io/documents.py: written and read back it is the same object and the
same bytes, a malformed one is one InputError naming the file and the field; and no module outside
io/ reads or writes JSON itself."""

from __future__ import annotations

import ast
import json
from pathlib import Path

import numpy as np
import pytest

from stbtools.errors import InputError
from stbtools.io import documents as d

EYE = np.eye(4).tolist()
VERDICT = d.Judgement(True, (2,), ("berry 2",), False, False, (), (), "", 0.0012, False, "off_centre")
PLAN = d.PlanDocument(
    status="planned",
    reason="",
    cause="",
    target_id=3,
    collision_checks=12,
    grasp_candidates_tried=2,
    occupancy=d.OccupancyRecord(40, 30, 0.002, 0.0),
    camera_to_base=EYE,
    opening_max_m=0.065,
    finger_length_m=0.05,
    joints=["joint1"],
    supports=[d.SupportRecord("floor", [0.0, 0.0, -1.0], 0.0)],
    scene_cloud_pushed=False,
    target_centre_base=[0.3, 0.0, 0.2],
    grasp=d.GraspRecord(EYE, EYE, 0.04, 0.03, 0.004),
    trajectory_rad=[[0.0] * 6, [0.1] * 6],
    pregrasp_index=0,
    jaws=[d.JawPhase("transit", 0, 1, 0.04, 0.04), d.JawPhase("closing", 1, 1, 0.04, 0.03)],
    scene="000000",
    condition="oracle",
    obstacles=d.ObstaclesRecord("obstacles.npz", [1, 2], 5, 6, 7),
    verdict=VERDICT,
)
NO_PLAN = d.PlanDocument("no_plan", "no ripe berry", "no_target", None, 0, 0, d.OccupancyRecord(0, 0, 0.002, 0.0),
                         EYE, 0.065, 0.05, ["joint1"])  # fmt: skip
ATTEMPT = d.Attempt(3, True, True, "", "off_centre", False, 12, VERDICT)
SCENE = d.SceneEvaluation("000000", 4, 3, 100, {"3": d.ReachRecord(True, "", 4)},
                          {"oracle": [ATTEMPT, d.Attempt(4, False, False, "no IK", "no_ik", False, 3)]},
                          {"oracle": 3, "partial": None})  # fmt: skip
CONDITION = d.ConditionSummary(2, 1, 1, 0, 0, 1, 0, 0, 0, 0.5, 0.0, 0.0, 1.0, 0.5, 0.0, {"no_ik": 1}, 1, 0)
CALIBRATION = d.CalibrationRecord("residual", 0.75, 0.5, 1.4, (0.5, 0.8, 0.95), (0.9, 1.2, 1.6), "validation")
METRICS_ROW = d.SampleMetrics("a", {"cd_l1_mm": 1.5, "fscore_1mm": 0.4, "n_points": 512})
SPLIT = d.Split(["train/a.npz"], ["val/b.npz"], [], seed=4, fractions={"val": 0.2, "test": 0.2}, berries=2)
INSTANCES = d.InstancesIndex(
    "000000",
    [d.InstanceRecord(1, "ripe", 0.9, "ripe", points=40, centroid_m=[0.0, 0.01, 0.4], cloud="001_ripe.ply")],
    [d.DroppedRecord(2, "unripe", "12 points, below 30", "002_unripe.dropped.ply"), d.DroppedRecord(3, "ripe", "x")],
    scene_cloud="scene.ply",
)
IMAGE_INSTANCES = d.InstancesIndex(
    "img", [d.InstanceRecord(1, "ripe", 1.0, "", bbox_px=[1, 2, 3, 4], area_px=9, centroid_px=[2.5, 3.5])], [], False
)

CASES = [
    (d.read_plan, d.write_plan, PLAN),
    (d.read_plan, d.write_plan, NO_PLAN),
    (d.read_plan_summary, d.write_plan_summary, d.PlanSummary(1, [d.PlanRow("f", "planned", 3, 20, "")])),
    (d.read_scene_evaluation, d.write_scene_evaluation, SCENE),
    (
        d.read_evaluate_summary,
        d.write_evaluate_summary,
        d.EvaluateSummary({"oracle": CONDITION}, {}, 1, [d.SceneFailure("000001", "no truth")], [SCENE]),
    ),  # fmt: skip
    (
        d.read_run_summary,
        d.write_run_summary,
        d.RunSummary("/frames", "colour", "template", 1, [d.RunRow("f", 2, 1, 3, True, "")], [d.Failure("g", "bad")]),
    ),  # fmt: skip
    (d.read_sample_metrics, d.write_sample_metrics, METRICS_ROW),
    (
        d.read_metrics,
        d.write_metrics,
        d.MetricsSummary(
            "template", 1, {"cd_l1_mm": d.Statistic(1.5, 1.5, 1.5)}, {"cd_l1_mm": "CD-L1"}, [METRICS_ROW], None
        ),
    ),  # fmt: skip
    (d.read_qa_record, d.write_qa_record, d.QARecord("a", False, [], "a.npz", 0.001, 0.002, 0.9, 0.0, "origin")),
    (
        d.read_qa,
        d.write_qa,
        [d.QARecord("a", True, ["could not be checked: bad"]), d.QARecord("b", False, [], "b.npz")],
    ),
    (
        d.read_alignment_record,
        d.write_alignment_record,
        d.AlignmentRecord("a", "a.ply", EYE, 1.0, 0.001, 0.002, 0.0, 0.1, "origin", "search", {"k": 1}, 0),
    ),  # fmt: skip
    (
        d.read_decisions,
        d.write_decisions,
        d.Decisions("label-decisions", [d.Decision("a", "accept"), d.Decision("b", "fitted", EYE)]),
    ),  # fmt: skip
    (
        d.read_changes,
        d.write_changes,
        d.Changes("decisions.json", [d.Change("a", "accept", True), d.Change("b", "fitted", True, 5.2)]),
    ),
    (d.read_synth_dataset, d.write_synth_dataset, d.SynthDataset({"pairs": 2}, {"train": ["p/a.npz"]}, {"seed": 0})),
    (
        d.read_coco,
        d.write_coco,
        d.CocoDocument(
            [d.CocoImage(1, "000000.png", 4, 2)],
            [d.CocoAnnotation(1, 1, 2, 0, d.CocoRle([2, 4], [3, 2, 3]), 2, [1, 1, 1, 2])],
            [d.CocoCategory(2, "unripe", "strawberry")],
        ),
    ),
    (d.read_calibrations, d.write_calibrations, {"residual": CALIBRATION}),
    (
        d.read_train_log,
        d.write_train_log,
        d.TrainLog(
            {"epochs": 2},
            {"points": 512},
            0,
            d.WeightsRecord("w.pt", "ab12"),
            2,
            1.25,
            9,
            3,
            ["x"],
            ["v"],
            [d.EpochRecord(1, 2.5, 1.5, 0.4), d.EpochRecord(2, 2.0, 1.25, 0.8)],
            CALIBRATION,
        ),
    ),  # fmt: skip
    (
        d.read_train_log,
        d.write_train_log,
        d.TrainLog({}, {}, 0, None, 1, None, 3, 0, [], [], [d.EpochRecord(1, 2.5, None, 0.4)]),
    ),
    (
        d.read_report_document,
        d.write_report_document,
        d.ReportDocument(
            "/r",
            "1.0",
            [{"folder": "c", "stage": "complete"}],
            [],
            [{"method": "template"}],
            [],
            [],
            [],
            [],
            {"cd_l1_mm": "CD-L1"},
            [{"path": "c/a.ply", "problem": "missing"}],
            None,
            {"distributions": "figures/distributions.png", "calibration": None},
        ),
    ),  # fmt: skip
    (
        d.read_demo_summary,
        d.write_demo_summary,
        d.DemoSummary(
            0,
            2,
            3,
            {"template": 1.5},
            {"template": None},
            1,
            2,
            {"oracle": CONDITION},
            ["s"],
            [{"path": "x", "problem": "missing"}],
            "/out/report/index.html",
        ),
    ),  # fmt: skip
    (d.read_split, d.write_split, SPLIT),
    (d.read_split, d.write_split, d.Split(["train/a.npz"], [], ["test/a.npz"])),
    (d.read_pcn, d.write_pcn, [d.PcnCategory("strawberry", "strawberry", ["a"], [], ["b"])]),
    (
        d.read_colmap_cameras,
        d.write_colmap_cameras,
        {"1": d.ColmapCamera("SIMPLE_RADIAL", 64, 48, [50.0, 32.0, 24.0, 0.01], 50.0, 50.0, 32.0, 24.0)},
    ),  # fmt: skip
    (d.read_colmap_poses, d.write_colmap_poses, d.ColmapPoses("model units", [d.ColmapImage("a.png", 1, 1, EYE)])),
    (d.read_model_summary, d.write_model_summary, d.ModelSummary(3, 2, 150, 0.5, ("only 2 of 3 images registered",))),
    (d.read_instances, d.write_instances, INSTANCES),
    (d.read_instances, d.write_instances, IMAGE_INSTANCES),
]


@pytest.mark.parametrize("read, write, document", CASES, ids=lambda c: getattr(c, "__name__", ""))
def test_a_document_round_trips_to_the_same_object_and_bytes(tmp_path, read, write, document):
    path = tmp_path / "doc.json"
    write(path, document)
    again = read(path)
    assert again == document
    first = path.read_bytes()
    write(path, again)
    assert path.read_bytes() == first


def test_optional_flat_and_rest_fields_keep_the_on_disk_layout(tmp_path):
    d.write_plan(tmp_path / "p.json", NO_PLAN)
    assert "grasp" not in json.loads((tmp_path / "p.json").read_text())  # absent, not null
    assert json.loads((tmp_path / "p.json").read_text())["target_id"] is None  # a required field is written as null
    d.write_scene_evaluation(tmp_path / "s.json", SCENE)
    attempt = json.loads((tmp_path / "s.json").read_text())["conditions"]["oracle"][0]
    assert attempt["hit_ids"] == [2] and attempt["cause"] == "off_centre" and "verdict" not in attempt
    d.write_sample_metrics(tmp_path / "m.json", METRICS_ROW)
    assert json.loads((tmp_path / "m.json").read_text()) == {
        "sample": "a",
        "cd_l1_mm": 1.5,
        "fscore_1mm": 0.4,
        "n_points": 512,
    }
    d.write_synth_dataset(tmp_path / "dataset.json", d.SynthDataset({"pairs": 2}, {}, {"seed": 7}))
    assert json.loads((tmp_path / "dataset.json").read_text())["seed"] == 7
    assert d.read_synth_dataset(tmp_path).config == {"seed": 7}  # the folder names its dataset.json


@pytest.mark.parametrize(
    "read, doc, message",
    [
        (d.read_plan_summary, [1], "expected a JSON object"),
        (d.read_plan_summary, {"planned": 1}, "has no 'per_frame'"),
        (d.read_plan_summary, {"planned": "1", "per_frame": []}, "planned must be int"),
        (d.read_plan_summary, {"planned": True, "per_frame": []}, "planned must be int"),
        (d.read_plan_summary, {"planned": 0, "per_frame": [{"frame": "f"}]}, r"per_frame\[0\] has no 'status'"),
        (d.read_sample_metrics, {"sample": "a", "cd_l1_mm": "x"}, "cd_l1_mm must be a number"),
        (d.read_qa, {"sample": "a"}, "must be a list"),
        (
            d.read_changes,
            {"decisions": "d", "samples": [{"sample": "a", "decision": "accept", "decided": 1}]},
            r"samples\[0\].decided must be bool",
        ),  # fmt: skip
        (d.read_calibrations, {"residual": {"method": "residual"}}, "residual has no 'floor_mm'"),
        (d.read_coco, {"images": [], "annotations": [{"id": 1}], "categories": []}, r"annotations\[0\] has no"),
        (d.read_split, {"seed": 1}, "not a split file"),
        (d.read_split, {"train": ["a.npz", 3]}, r"train\[1\] must be str"),
        (d.read_pcn, {"taxonomy_id": "s"}, "must be a list"),
        (d.read_colmap_cameras, {"1": {"model": "PINHOLE", "width": "64"}}, "1.width must be int"),
        (d.read_colmap_poses, {"units": "m", "images": [{"name": "a.png"}]}, r"images\[0\] has no 'image_id'"),
        (d.read_model_summary, {"images": 1, "registered": 1, "points": 0, "warnings": []}, "no 'mean_reprojection"),
        (d.read_instances, {"frame": "f", "instances": [{"id": 1, "label": "ripe"}], "dropped": []}, "has no 'score'"),
        (d.check_document, {"frame": "f"}, "has no 'instances'"),
    ],
)
def test_a_malformed_document_is_one_input_error_naming_file_and_field(tmp_path, read, doc, message):
    path = tmp_path / (d.INSTANCES_FILE if read is d.check_document else "bad.json")
    path.write_text(json.dumps(doc))
    with pytest.raises(InputError, match=message) as error:
        read(path)
    assert error.value.path == path


def test_unknown_keys_are_ignored(tmp_path):
    path = tmp_path / "summary.json"
    path.write_text(json.dumps({"planned": 0, "per_frame": [], "added_later": 1}))
    assert d.read_plan_summary(path) == d.PlanSummary(0, [])


def test_the_stage_documents_keep_their_bytes(tmp_path):
    """The bytes the stages wrote before these dataclasses (sorted keys, optional keys absent)."""
    d.write_instances(tmp_path / "i.json", IMAGE_INSTANCES)
    assert json.loads((tmp_path / "i.json").read_text()) == {
        "frame": "img",
        "instances": [
            {
                "id": 1,
                "label": "ripe",
                "score": 1.0,
                "class_name": "",
                "bbox_px": [1, 2, 3, 4],
                "area_px": 9,
                "centroid_px": [2.5, 3.5],
            }
        ],  # fmt: skip
        "dropped": [],
        "depth": False,
    }
    d.write_instances(tmp_path / "i.json", INSTANCES)
    doc = json.loads((tmp_path / "i.json").read_text())
    assert "depth" not in doc and doc["dropped"][1] == {"id": 3, "label": "ripe", "reason": "x"}
    d.write_split(tmp_path / "s.json", d.Split(["train/a.npz"]))
    assert (
        tmp_path / "s.json"
    ).read_text() == '{\n  "test": [],\n  "train": [\n    "train/a.npz"\n  ],\n  "val": []\n}\n'
    d.write_model_summary(tmp_path / "m.json", d.ModelSummary(3, 2, 150, 0.5, ("w",)))
    assert json.loads((tmp_path / "m.json").read_text()) == {
        "images": 3, "registered": 2, "points": 150, "mean_reprojection_error_px": 0.5, "warnings": ["w"]
    }  # fmt: skip


def test_check_document_reads_a_known_name_with_its_reader_and_others_as_json(tmp_path):
    (tmp_path / "split.json").write_text(json.dumps({"train": "a.npz"}))
    with pytest.raises(InputError, match="train must be a list"):
        d.check_document(tmp_path / "split.json")
    (tmp_path / "other.json").write_text(json.dumps({"train": "a.npz"}))
    d.check_document(tmp_path / "other.json")  # no document of stbtools by that name: JSON is enough
    (tmp_path / "other.json").write_text("{")
    with pytest.raises(InputError):
        d.check_document(tmp_path / "other.json")


RAW_JSON = {"read_json", "write_json"}


def _raw_json_uses(tree: ast.AST) -> list[int]:
    """Lines that import ``read_json``/``write_json`` or reach them as an attribute (``atomic.read_json``)."""
    lines = []
    for node in ast.walk(tree):
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            lines += [node.lineno for a in node.names if a.name.rsplit(".", 1)[-1] in RAW_JSON]
        elif isinstance(node, ast.Attribute) and node.attr in RAW_JSON:
            lines.append(node.lineno)
    return lines


def test_the_raw_json_rule_sees_imports_and_attributes():
    source = "from stbtools.io.atomic import read_json\nfrom stbtools.io import atomic\natomic.write_json(p, 1)\n"
    assert _raw_json_uses(ast.parse(source)) == [1, 3]


def test_only_io_reads_and_writes_json():
    """Every JSON document has its typed reader and writer in io/: no module outside it uses the raw ones."""
    package = Path(d.__file__).parents[1]
    offenders = [
        f"{path.relative_to(package)}:{line}"
        for path in sorted(package.rglob("*.py"))
        if not path.is_relative_to(package / "io")
        for line in _raw_json_uses(ast.parse(path.read_text(), str(path)))
    ]
    assert offenders == []
