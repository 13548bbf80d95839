"""Reports: numbers recomputed from the per-sample files, missing and corrupt parts listed,
baseline differences, and the HTML/Markdown written from the templates."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from stbtools.cli.report import app
from stbtools.complete import CompleteConfig
from stbtools.complete.run import complete_folder
from stbtools.io.clouds import CompletionPair, write_pair
from stbtools.plan.evaluate import evaluate_folder
from stbtools.report import write_report
from stbtools.report.assemble import best_and_worst, paired_detections, partial_keys
from stbtools.synth.ellipsoid_scenes import ClustersConfig, clusters_folder

runner = CliRunner()


def _sphere(n: int, rng: np.random.Generator, radius: float = 0.016) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return radius * v / np.linalg.norm(v, axis=1, keepdims=True)


def _results(root: Path, seed: int = 0) -> Path:
    """Two completion methods on six sphere pairs (one pair corrupt), one planning scene, QA flags."""
    rng = np.random.default_rng(seed)
    pairs = root / "pairs"
    for k in range(6):
        centre = np.array([0.0, 0.0, 0.35 + 0.01 * k])
        complete = _sphere(893, rng) + centre
        partial = complete[complete[:, 2] < centre[2]][:400]
        write_pair(pairs / f"p{k}.npz", CompletionPair(partial, complete, np.eye(4)))
    (pairs / "p5.npz").write_bytes(b"broken")
    for method in ("ellipsoid", "none"):
        complete_folder(pairs, root / "complete" / method, CompleteConfig(method))
    # Seed 0 makes a cluster without a ripe berry, which the evaluation refuses as a bad scene.
    clusters_folder(root / "clusters", ClustersConfig(count=1, seed=seed + 1, berries=4))
    evaluate_folder(root / "clusters", root / "plan-evaluate")
    (root / "complete" / "ellipsoid" / "qa.json").write_text(
        json.dumps(
            [
                {"sample": "p0", "flagged": True, "reasons": ["partial is 4.0 mm from the ground truth on average"]},
                {"sample": "p1", "flagged": False, "reasons": []},
            ]
        )
    )
    return root


@pytest.fixture(scope="module")
def results(tmp_path_factory) -> Path:
    return _results(tmp_path_factory.mktemp("results"))


@pytest.mark.slow
def test_numbers_match_the_per_sample_files(results, tmp_path):
    doc = write_report(results, tmp_path / "rep")
    for section in doc["completion"]:
        rows = [json.loads(p.read_text()) for p in sorted((results / section["folder"]).glob("*.metrics.json"))]
        cd = np.array([r["cd_l1_mm"] for r in rows])
        assert section["samples"] == len(rows) == 5
        assert section["cd_l1_mm"]["mean"] == pytest.approx(cd.mean(), rel=1e-12)
        assert section["cd_l1_mm"]["median"] == pytest.approx(np.median(cd), rel=1e-12)
        assert section["cd_l1_mm"]["p90"] == pytest.approx(np.percentile(cd, 90), rel=1e-12)
        for t in (1, 2, 5):
            assert section[f"fscore_{t}mm"]["mean"] == pytest.approx(np.mean([r[f"fscore_{t}mm"] for r in rows]))
        assert section["best"][0]["cd_l1_mm"] == cd.min() and section["worst"][0]["cd_l1_mm"] == cd.max()
        assert [r["cd_l1_fps_mm"] for r in section["per_sample"]] == [r["cd_l1_fps_mm"] for r in rows]
        assert all(e["render"] and (tmp_path / "rep" / e["render"]).is_file() for e in section["best"])
    methods = {c["method"]: c["cd_l1_mm"]["mean"] for c in doc["completion"]}
    assert methods["ellipsoid"] < methods["none"]  # the fit recovers the hidden half of a sphere
    scenes = [json.loads(p.read_text()) for p in (results / "plan-evaluate").glob("cluster_*.json")]
    for condition, row in doc["planning"][0]["conditions"].items():
        records = [a for s in scenes for a in s["conditions"][condition]]
        assert row["detections"] == len(records)
        assert row["attempts"] == sum(a["planned"] for a in records)
        assert row["successes"] == sum(a.get("success", False) for a in records)
        assert sum(row["failures"].values()) == row["detections"] - row["successes"]
        assert row["reachable"] == sum(a.get("reachable", False) for a in records)
    evaluated = json.loads((results / "plan-evaluate" / "summary.json").read_text())["comparison"]
    assert doc["planning"][0]["paired"] == {  # the same pairing of detections as evaluate's
        k.removeprefix("paired_"): v for k, v in evaluated.items() if k.startswith("paired_")
    }
    assert set(doc["planning"][0]["paired"]) == {"completed", "completed_sigma"}
    assert "Completed against the better partial" in (tmp_path / "rep" / "report.md").read_text()
    examples = doc["planning"][0]["examples"]
    assert examples and all(e["render"] and (tmp_path / "rep" / e["render"]).is_file() for e in examples)
    for e in examples:  # the first success, and the first hit (else the first planned failure)
        records = [a for s in sorted(scenes, key=lambda s: s["scene"]) for a in s["conditions"][e["condition"]]]
        if e["kind"] == "best":
            first = next(a for a in records if a.get("success"))
        else:
            first = next((a for a in records if a.get("hit")), None) or next(
                a for a in records if a["planned"] and not a.get("success")
            )
        assert e["attempt"]["target_id"] == first["target_id"]
    failures = {(f["stage"], f["sample"]) for f in doc["failures"]}
    assert failures == {("complete", "p5")} and "malformed .npz" in doc["failures"][0]["message"]
    assert doc["qa"][0]["flagged"] == [
        {"sample": "p0", "reasons": ["partial is 4.0 mm from the ground truth on average"]}
    ]
    assert doc["missing"] == []
    html = (tmp_path / "rep" / "index.html").read_text()
    assert "Failures by cause" in html and 'src="figures/plan_' in html
    assert f"{methods['ellipsoid']:.2f}" in html and "CD-L1 (Chamfer distance)" in html and "malformed .npz" in html
    markdown = (tmp_path / "rep" / "report.md").read_text()
    assert f"| ellipsoid | 5 | {methods['ellipsoid']:.2f} |" in markdown


def test_missing_and_corrupt_parts_are_listed(results, tmp_path):
    import shutil

    broken = Path(shutil.copytree(results, tmp_path / "broken"))
    (broken / "complete" / "none" / "p1.metrics.json").write_text("{not json")
    (broken / "complete" / "none" / "p2.ply").unlink()
    (broken / "plan-evaluate" / "manifest.json").write_text("")
    doc = write_report(broken, tmp_path / "rep")
    problems = {m["path"]: m["problem"] for m in doc["missing"]}
    assert problems["complete/none/p1.metrics.json"].startswith("unreadable: malformed JSON: Expecting property name")
    assert problems["complete/none/p2.ply"] == "missing (listed as written for sample 'p2')"
    assert problems["plan-evaluate/manifest.json"].startswith("unreadable")
    none = next(c for c in doc["completion"] if c["method"] == "none")
    assert none["samples"] == 4 and doc["planning"] == []
    assert "complete/none/p2.ply" in (tmp_path / "rep" / "index.html").read_text()


@pytest.mark.slow
def test_baseline_matches_samples_by_content(results, tmp_path):
    """The baseline's pairs: p0 and p1 as they are, p1 also renamed, p2 another berry under its
    name; the comparison is of p0 and p1 (twice: by content), p2 is not compared (exit 1)."""
    import shutil

    other = tmp_path / "other"
    pairs = other / "pairs"
    pairs.mkdir(parents=True)
    for name in ("p0", "p1"):
        shutil.copy(results / "pairs" / f"{name}.npz", pairs / f"{name}.npz")
    shutil.copy(results / "pairs" / "p1.npz", pairs / "renamed.npz")
    rng = np.random.default_rng(7)
    sphere = _sphere(893, rng) + [0.0, 0.05, 0.4]
    write_pair(pairs / "p2.npz", CompletionPair(sphere[sphere[:, 2] < 0.4][:400], sphere, np.eye(4)))
    complete_folder(pairs, other / "complete" / "ellipsoid", CompleteConfig("ellipsoid"))
    shutil.copytree(results / "plan-evaluate", other / "plan-evaluate")
    result = runner.invoke(app, [str(results), str(tmp_path / "rep"), "--baseline", str(other)])
    assert result.exit_code == 1, result.output
    assert "error: ellipsoid: p2 not compared: another partial cloud under the same name" in result.output
    assert "warning: ellipsoid: compared on the 2 samples both folders have" in result.output
    assert result.output.count("error:") == 1  # the left-out samples are a warning
    doc = json.loads((tmp_path / "rep" / "report.json").read_text())
    [row] = doc["baseline"]["completion"]  # "none" is in the current results only
    assert row["method"] == "ellipsoid" and row["shared_samples"] == 2
    assert row["not_compared"] == [{"sample": "p2", "reason": "another partial cloud under the same name"}]
    assert row["left_out"] == 3  # p3 and p4 in the current results, renamed in the baseline
    now = {r["sample"]: r["cd_l1_mm"] for r in doc["completion"][0]["per_sample"]}
    before = {r["sample"]: r["cd_l1_mm"] for r in write_report(other, tmp_path / "rep2")["completion"][0]["per_sample"]}
    expected = np.mean([now["p0"], now["p1"]]) - np.mean([before["p0"], before["p1"]])
    assert row["cd_l1_mm"]["delta"] == pytest.approx(expected, abs=1e-12)
    assert {r["condition"] for r in doc["baseline"]["planning"]} == {
        "partial",
        "partial_centred",
        "completed",
        "completed_sigma",
        "oracle",
    }
    html = (tmp_path / "rep" / "index.html").read_text()
    assert "Against the baseline" in html and "another partial cloud under the same name" in html
    for entry in doc["baseline"]["planning"]:  # the same evaluation: every detection agrees
        paired = entry["paired"]
        detections = doc["planning"][0]["conditions"][entry["condition"]]["detections"]
        assert paired["detections"] == detections > 0 and paired["not_compared_scenes"] == []
        assert paired["success"] == paired["clean"] == {"current_only": 0, "baseline_only": 0, "p_value": 1.0}
    scene = next((other / "plan-evaluate").glob("cluster_*.json"))
    record = json.loads(scene.read_text())
    assert record["scene_sha256"] == doc["planning"][0]["scene_sha256"][scene.stem] != ""
    record["scene_sha256"] = "0" * 64  # another scene under the same name
    scene.write_text(json.dumps(record))
    result = runner.invoke(app, [str(results), str(tmp_path / "rep3"), "--baseline", str(other)])
    assert result.exit_code == 1
    assert f"error: completed: scene {scene.stem} not compared: other scene files under the same name" in result.output
    paired = json.loads((tmp_path / "rep3" / "report.json").read_text())["baseline"]["planning"][0]["paired"]
    assert paired["detections"] == 0 and paired["not_compared_scenes"] == [scene.stem]


def test_paired_detections_count_what_one_run_alone_achieved():
    """Detections of three scenes: s0 the same in both runs, s1 recorded before scene hashes (paired
    by name), s2 other files under its name (left out). The current run succeeds alone on 7
    detections, the baseline alone on none; clean successes split 2 and 1."""

    def section(outcomes: dict, digests: dict) -> dict:
        return {"scene_sha256": digests, "outcomes": {"completed": outcomes}}

    now, before = {}, {}
    for k in range(10):
        now[f"s0/{k}"] = {"success": k < 7, "clean": k < 2}
        before[f"s0/{k}"] = {"success": False, "clean": k == 9}
    now["s1/0"] = before["s1/0"] = {"success": True, "clean": True}
    now["s2/0"], before["s2/0"] = {"success": True, "clean": True}, {"success": False, "clean": False}
    now["s3/0"] = {"success": True, "clean": True}  # in one run only
    paired = paired_detections(
        section(now, {"s0": "a", "s1": "", "s2": "b", "s3": "c"}),
        section(before, {"s0": "a", "s1": "x", "s2": "c"}),
        "completed",
    )
    assert paired["detections"] == 11 and paired["not_compared_scenes"] == ["s2"] and paired["unverified_scenes"] == 1
    assert paired["success"] == {"current_only": 7, "baseline_only": 0, "p_value": pytest.approx(2 / 2**7)}
    assert paired["clean"] == {"current_only": 2, "baseline_only": 1, "p_value": pytest.approx(1.0)}


def test_pairs_are_found_through_the_manifest_or_pairs(results, tmp_path):
    import shutil

    moved = Path(shutil.copytree(results / "complete", tmp_path / "moved" / "complete"))
    doc = write_report(moved.parent, tmp_path / "rep")
    ellipsoid = next(c for c in doc["completion"] if c["method"] == "ellipsoid")
    assert all(r["pair"] == str(results / "pairs" / f"{r['sample']}.npz") for r in ellipsoid["per_sample"])
    assert all(e["render_missing"] is None for e in ellipsoid["best"] + ellipsoid["worst"])
    (tmp_path / "elsewhere").mkdir()
    shutil.copy(results / "pairs" / "p0.npz", tmp_path / "elsewhere" / "p0.npz")
    doc = write_report(moved.parent, tmp_path / "rep3", pairs=[tmp_path / "elsewhere"])
    found = {r["sample"]: r["pair"] for r in doc["completion"][0]["per_sample"]}
    assert found["p0"] == str(tmp_path / "elsewhere" / "p0.npz") and found["p1"] == str(results / "pairs" / "p1.npz")


def test_best_and_worst_are_disjoint_and_count_a_berry_once():
    rows = [{"sample": f"s{k}", "cd_l1_mm": cd, "berry": berry} for k, (cd, berry) in
            enumerate([(1.0, "a"), (2.0, "b"), (3.0, "c"), (9.0, "d"), (9.0, "d"), (9.0, "d")])]  # fmt: skip
    best, worst = best_and_worst(rows)
    assert [r["sample"] for r in best] == ["s0", "s1", "s2"]
    assert [r["sample"] for r in worst] == ["s5"]  # the three copies of berry d, once; no sample twice
    best, worst = best_and_worst(rows[:2])
    assert [r["sample"] for r in best] == ["s0", "s1"] and worst == []


def test_translated_copies_share_a_berry_key_and_not_a_content_key():
    rng = np.random.default_rng(3)
    partial = _sphere(300, rng) + [0.01, 0.02, 0.4]
    exact, berry = partial_keys(partial)
    shifted_exact, shifted_berry = partial_keys(partial + [0.003, -0.0007, 0.01])
    assert berry == shifted_berry and exact != shifted_exact
    assert partial_keys(partial[::-1])[1] != berry  # another cloud (here: other point order) is another key


def test_not_a_results_folder_is_one_line(tmp_path):
    result = runner.invoke(app, [str(tmp_path / "nope"), str(tmp_path / "rep")])
    assert result.exit_code == 2
    assert f"error: {tmp_path / 'nope'}: results folder not found" in result.output
    empty = tmp_path / "empty"
    empty.mkdir()
    result = runner.invoke(app, [str(empty), str(tmp_path / "rep")])
    assert result.exit_code == 2  # an empty report of nothing would pass for a result
    assert f"error: {empty}: no manifest.json anywhere below: not a folder of stbtools results" in result.output
    assert not (tmp_path / "rep").exists()
