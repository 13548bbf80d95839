"""The evaluation at several numbers of views (`evaluate --views 1,2`): each condition at each,
completed_unknown, hits by cause, plans that say their views and map and are re-judged, the
report's hit rate against views and the plans' 3-D views."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

pytest.importorskip("coal")
pytest.importorskip("pxr")
pytest.importorskip("octomap")

from stbtools.cli.main import app
from stbtools.complete import CompleteConfig
from stbtools.errors import ConfigError
from stbtools.io.batchlog import LOG, read_batch_log
from stbtools.io.clouds import read_npz
from stbtools.io.documents import Judgement, as_json_value
from stbtools.plan.evaluate import HIT_CAUSES, EvaluateConfig, evaluate_folder, hit_cause, split_key
from stbtools.plan.judge import rejudge_folder
from stbtools.plan.reach import ReachConfig

runner = CliRunner()
SMALL = ["--layout", "cluster", "--berries", "4", "5", "--leaves", "1", "2", "--distance-m", "0.3", "0.34"]
CONFIG = EvaluateConfig(
    conditions="partial,partial_centred,completed,completed_unknown",
    views="1,2",
    complete=CompleteConfig("ellipsoid"),
    reach=ReachConfig(reach_samples=60, reach_path_iterations=2000),
    html="all",
)


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("views")
    scenes, out = root / "scenes", root / "eval"
    result = runner.invoke(app, ["synth", "scenes", str(scenes), "--count", "1", "--seed", "5", "--views", "2", *SMALL])
    assert result.exit_code == 0, result.output
    evaluate_folder(scenes, out, CONFIG)
    return scenes, out


def test_each_condition_at_each_number_of_views_with_hits_by_cause(evaluated):
    _, out = evaluated
    summary = json.loads((out / "summary.json").read_text())
    keys = [f"{c}@{n}v" for n in (1, 2) for c in ("partial", "partial_centred", "completed", "completed_unknown")]
    assert sorted(summary["conditions"]) == sorted(keys)
    for row in summary["conditions"].values():
        assert set(row["hits_by_cause"]) == set(HIT_CAUSES) and sum(row["hits_by_cause"].values()) == row["hits"]
    # A second view detects at least what the first did.
    assert summary["conditions"]["completed@2v"]["detections"] >= summary["conditions"]["completed@1v"]["detections"]
    assert "hit_rate_ratio_completed_unknown@2v_over_partial@2v" in summary["comparison"]
    assert summary["comparison"]["better_partial@1v"] in ("partial@1v", "partial_centred@1v")
    for views in (1, 2):  # each completed condition paired with the better partial on the same detections
        better = summary["comparison"][f"better_partial@{views}v"]
        for name in ("completed", "completed_unknown"):
            key = f"{name}@{views}v"
            rows = {c: {(s["scene"], a["target_id"]): a for s in summary["per_scene"] for a in s["conditions"][c]}
                    for c in (key, better)}  # fmt: skip
            clean = {c: {t for t, a in r.items() if a.get("success") and not a.get("hit")} for c, r in rows.items()}
            paired = summary["comparison"][f"paired_{key}"]
            assert set(rows[key]) == set(rows[better]) and paired["partial"] == better
            assert paired["detections"] == len(rows[key]) > 0
            assert paired["clean"]["completed_only"] == len(clean[key] - clean[better])
            assert paired["clean"]["partial_only"] == len(clean[better] - clean[key])
            assert 0 < paired["clean"]["p_value"] <= 1 and 0 < paired["success"]["p_value"] <= 1
    # The batch log holds each attempt's CPU time, and the unknown map's and bodies' of the scene.
    [record] = read_batch_log(out / LOG).records
    attempts = sum(row["detections"] for row in summary["conditions"].values())
    assert sum(k.endswith("/plan_cpu_s") for k in record.timings) == attempts
    assert {"unknown_map@1v_cpu_s", "unknown_map@2v_cpu_s", "completed_unknown@2v/bodies_cpu_s"} <= set(record.timings)


def test_each_plan_says_its_views_and_map_and_is_rejudged_the_same(evaluated):
    scenes, out = evaluated
    record = json.loads((out / "000000.json").read_text())
    verdicts = rejudge_folder(out, scenes)
    planned = 0
    for key, attempts in record["conditions"].items():
        condition, views = split_key(key)
        for attempt in attempts:
            folder = out / "000000" / key / f"{attempt['target_id']:03d}"
            plan = json.loads((folder / "plan.json").read_text())
            assert plan["views"] == list(range(views)) and plan["condition"] == key
            assert plan["unknown"]["mode"] == ("obstacle" if condition == "completed_unknown" else "free")
            arrays = read_npz(folder / "obstacles.npz")
            assert ("unknown" in arrays) == (condition == "completed_unknown")
            if condition == "completed_unknown":
                assert len(arrays["unknown"]) == plan["unknown"]["voxels"] == plan["obstacles"]["unknown_voxels"] > 0
            if attempt["planned"]:
                planned += 1
                verdict = as_json_value(verdicts[("000000", key, attempt["target_id"])])
                assert {k: attempt[k] for k in verdict} == verdict
                assert (attempt.get("hit_cause") is not None) == attempt["hit"]
                page = (folder / "plan.html").read_text()
                for trace in ("TCP path", "arm and gripper", f"target berry {attempt['target_id']} (truth)"):
                    assert f'"name":"{trace}"' in page
                assert ("map: unknown space (an obstacle)" in page) == (condition == "completed_unknown")
                assert "<script src=" not in page  # self-contained: plotly.js is inside
    assert planned == len(verdicts) > 0


def test_a_hit_is_counted_by_its_cause():
    def verdict(hit_ids, closing_only):
        return Judgement(bool(hit_ids), hit_ids, (), bool(closing_only), False, (), (), "", 0.0, True, "", closing_only)

    seen = frozenset({1, 2, 3})
    assert hit_cause(verdict((), ()), seen) is None and hit_cause(None, seen) is None
    assert hit_cause(verdict((2, 4), (2,)), seen) == "unseen"  # berry 4 no view saw
    assert hit_cause(verdict((2, 3), (3,)), seen) == "mapped"  # berry 2 touched on the way in
    assert hit_cause(verdict((2, 3), (2, 3)), seen) == "closing"


def test_the_report_shows_the_hit_rate_against_views(evaluated, tmp_path):
    _, out = evaluated
    result = runner.invoke(app, ["report", str(out), str(tmp_path / "report")])
    assert result.exit_code == 0, result.output
    report = json.loads((tmp_path / "report" / "report.json").read_text())
    section = report["planning"][0]
    assert set(section["by_views"]) == {"partial", "partial_centred", "completed", "completed_unknown"}
    assert list(section["by_views"]["completed"]) == ["1", "2"]
    assert (tmp_path / "report" / section["views_figure"]).stat().st_size > 10_000
    markdown = (tmp_path / "report" / "report.md").read_text()
    # The figure's path as Markdown shows text literally (its underscores escaped).
    assert "Hit rate (rho_h, hits / attempts) against views" in markdown and "hit\\_rate\\_views.png" in markdown
    for example in section["examples"]:
        if example["kind"].startswith("hit: "):
            assert example["attempt"]["hit_cause"] == example["kind"][5:]
            assert (tmp_path / "report" / example["view"]).read_text().count('"name":"TCP path"') == 1


@pytest.mark.parametrize("views", ["1,x", "1,1", "17", ""])
def test_bad_numbers_of_views_are_refused(views, tmp_path):
    with pytest.raises(ConfigError, match="views must be"):
        EvaluateConfig(views=views)
    result = runner.invoke(app, ["evaluate", str(tmp_path), str(tmp_path / "out"), "--views", views])
    assert result.exit_code == 2 and "views must be" in result.output
    assert len([line for line in result.output.splitlines() if line.startswith("error:")]) == 1
    assert not (tmp_path / "out").exists()
