"""`annotate align` and `annotate check` on folders: outputs, resume, starting poses, per-sample
errors, label review of synthetic corruptions and of the published stale copies."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import TEMPLATE, labelled_pairs, pose_errors
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from stbtools.align import Alignment
from stbtools.annotate import CheckConfig, check_folder, check_pair, fit_to_complete
from stbtools.cli.annotate import app
from stbtools.errors import InputError
from stbtools.io.clouds import CompletionPair, read_pair, write_ply
from stbtools.io.poses import read_pose
from stbtools.metrics import chamfer_l1
from stbtools.synth.partials import hanging_pose, synthetic_partial
from stbtools.types import Cloud

runner = CliRunner()


def annotate(*args):
    return runner.invoke(app, [str(a) for a in args])


def error_lines(result) -> list[str]:
    return [line for line in result.output.splitlines() if line.startswith("error:")]


@pytest.fixture
def template_file(tmp_path):
    path = tmp_path / "template.xyz"
    np.savetxt(path, TEMPLATE.points)
    return path


@pytest.fixture
def partials(tmp_path):
    """A folder of two simulated partials (PLY) with their true poses."""
    folder = tmp_path / "partials"
    folder.mkdir()
    poses = {}
    for k in range(2):
        pose = hanging_pose(np.random.default_rng(20 + k))
        write_ply(folder / f"berry{k}.ply", Cloud(synthetic_partial(TEMPLATE, pose, 0.4, seed=20 + k)))
        poses[f"berry{k}"] = pose
    return folder, poses


def test_align_writes_pose_json_and_published_npz_and_resumes(partials, template_file, tmp_path):
    folder, poses = partials
    write_ply(folder / "single.ply", Cloud(np.array([[0.0, 0.0, 0.3]])))
    out = tmp_path / "out"
    result = annotate("align", folder, out, "--template", template_file, "--depth-bias-m", 0)
    assert result.exit_code == 1  # one sample failed, the others were written
    assert error_lines(result) == [
        f"error: single: {folder / 'single.ply'}: partial cloud has 1 points; at least 10 are needed"
    ]
    for stem, pose in poses.items():
        record = json.loads((out / f"{stem}.json").read_text())
        assert {
            "transform",
            "scale",
            "fit_residual_m",
            "visible_chamfer_m",
            "free_space_violation",
            "ambiguity_rad",
            "method",
            "config",
            "seed",
            "view",
        } <= set(record)
        pair = read_pair(out / f"{stem}.npz")
        np.testing.assert_allclose(pair.transform, record["transform"])
        np.testing.assert_allclose(pair.complete, TEMPLATE.points @ pair.transform[:3, :3].T + pair.transform[:3, 3])
        assert len(pair.partial) == 512
        found = Alignment(pair.transform, 1.0, 0, 0, 0, 0, "origin", "")
        centre_m, axis_rad = pose_errors(found, pose)
        assert centre_m < 0.0015 and np.degrees(axis_rad) < 6
    before = (out / "berry0.npz").read_bytes()
    again = annotate("align", folder, out, "--template", template_file, "--depth-bias-m", 0)
    assert "2 already done (resumed)" in again.output and (out / "berry0.npz").read_bytes() == before


def test_align_from_picked_pairs_and_bad_pick_files(partials, template_file, tmp_path):
    folder, poses = partials
    picks = tmp_path / "picks"
    picks.mkdir()
    pose = poses["berry0"]
    chosen = TEMPLATE.points[[10, 300, 500, 800]]
    rows = np.c_[chosen, chosen @ pose[:3, :3].T + pose[:3, 3] + 0.001]  # picked with a 1 mm slip
    np.savetxt(picks / "berry0.csv", rows, delimiter=",", header="tx,ty,tz,px,py,pz", comments="")
    (picks / "berry1.json").write_text(json.dumps({"pairs": [{"template": [0, 0, 0], "partial": [0, 0, 0.3]}] * 2}))
    out = tmp_path / "out"
    result = annotate("align", folder, out, "--template", template_file, "--init", picks, "--depth-bias-m", 0)
    assert result.exit_code == 1
    assert error_lines(result) == [
        f"error: berry1: {picks / 'berry1.json'}: 2 picked pair(s): at least 3 are needed for a pose"
    ]
    record = json.loads((out / "berry0.json").read_text())
    assert record["method"].startswith("initial pose")
    assert np.abs(np.array(record["transform"])[:3, 3] - pose[:3, 3]).max() < 0.0015


def test_pick_files_of_collinear_points_or_no_4x4_are_refused(tmp_path):
    line = np.outer(np.linspace(0, 0.02, 4), [1.0, 0.5, 0.0])
    path = tmp_path / "line.json"
    path.write_text(json.dumps({"pairs": [{"template": list(p), "partial": list(p + [0, 0, 0.3])} for p in line]}))
    with pytest.raises(InputError, match=f"^{path}: the picked template points are \\(nearly\\) collinear"):
        read_pose(path)
    path.write_text(json.dumps({"transform": np.eye(3).tolist()}))
    with pytest.raises(InputError, match="expected a 4x4 'transform'"):
        read_pose(path)


def test_a_template_in_millimetres_stops_the_command_with_one_line(partials, tmp_path):
    folder, _ = partials
    path = tmp_path / "mm.xyz"
    np.savetxt(path, TEMPLATE.points * 1000)
    result = annotate("align", folder, tmp_path / "out", "--template", path)
    assert result.exit_code == 2
    assert error_lines(result) == [
        f"error: {path}: template extent 42 m is not a strawberry's (25-45 mm): "
        "is it in millimetres? templates must be in metres"
    ]


def test_check_flags_the_corrupted_labels_only_and_writes_a_review_sheet(tmp_path):
    kinds = labelled_pairs(tmp_path / "labels")
    out = tmp_path / "qa"
    result = annotate("check", tmp_path / "labels", out)
    assert result.exit_code == 0, result.output
    records = {r["sample"]: r for r in json.loads((out / "qa.json").read_text())}
    assert {s for s, r in records.items() if r["flagged"]} == {s for s, k in kinds.items() if k != "good"}
    assert "3 of 8 flagged" in result.output
    assert any("in front of observed points" in reason for reason in records["s7"]["reasons"])
    page = (out / "qa.html").read_text()
    for sample in ("s5", "s6", "s7"):
        assert f"renders/{sample}.png" in page and (out / "renders" / f"{sample}.png").read_bytes()[:4] == b"\x89PNG"
    assert not (out / "renders" / "s0.png").exists()


def test_check_finds_a_stale_transform_with_the_template():
    pose = hanging_pose(np.random.default_rng(3))
    partial = synthetic_partial(TEMPLATE, pose, 0.4, seed=3)
    complete = TEMPLATE.points @ pose[:3, :3].T + pose[:3, 3]
    stale = pose.copy()
    stale[:3, 3] += [0.2, -0.1, 0.3]  # the published translated copies keep the original's translation
    record = check_pair(CompletionPair(partial, complete, stale), template=TEMPLATE)
    assert record["flagged"] and record["reasons"] == [
        "transform_gt puts the template 374.2 mm from the stored ground truth (stale)"
    ]
    assert not check_pair(CompletionPair(partial, complete, pose), template=TEMPLATE)["flagged"]


@pytest.mark.slow
def test_check_on_the_published_test_labels(seed_data, tmp_path):
    template = seed_data / "template" / "strawberry_fruit.xyz"
    check_folder(seed_data / "test", tmp_path / "qa", CheckConfig(template=str(template)))
    records = json.loads((tmp_path / "qa" / "qa.json").read_text())
    stale = {r["sample"] for r in records if r["transform_error_m"] > 0.001}
    assert len(stale) == 28  # the translated copies (docs/formats.md)
    flagged = {r["sample"] for r in records if r["flagged"]}
    assert stale <= flagged and len(flagged - stale) <= 2  # at most ~5 % of the 39 good labels


def test_fit_to_complete_recovers_the_pose_of_a_whole_berry():
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("xyz", [0.3, -0.5, 2.0]).as_matrix()
    pose[:3, 3] = [0.02, -0.01, 0.35]
    found = fit_to_complete(TEMPLATE, TEMPLATE.points @ pose[:3, :3].T + pose[:3, 3])
    posed = TEMPLATE.points @ found[:3, :3].T + found[:3, 3]
    assert np.abs(posed - (TEMPLATE.points @ pose[:3, :3].T + pose[:3, 3])).max() < 1e-6


@pytest.mark.slow
def test_learned_prior_poses_the_published_labels_closely(seed_data, tmp_path):
    folder = tmp_path / "pairs"
    folder.mkdir()
    files = sorted((seed_data / "test").glob("*.npz"))[::10]
    for path in files:
        (folder / path.name).write_bytes(path.read_bytes())
    out = tmp_path / "out"
    template = seed_data / "template" / "strawberry_fruit.xyz"
    assert annotate("align", folder, out, "--template", template, "--prior", "learned").exit_code == 0
    cds = []
    for path in files:
        record = json.loads((out / f"{path.stem}.json").read_text())
        assert record["method"].startswith("learned prior") and record["fit_residual_m"] > 0
        cds.append(chamfer_l1(read_pair(out / path.name).complete, read_pair(path).complete))
    assert np.mean(cds) < 0.002  # 1.80 mm on these 7 (1.67 on all 67 test pairs; the geometric search: 2.12)
    bad = annotate("align", folder, tmp_path / "bad", "--template", template, "--prior", "psychic")
    assert bad.exit_code == 2 and "'psychic' is not one of 'none', 'learned'" in bad.output
