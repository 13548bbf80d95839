"""Hostile input and misuse, by family: nothing lost, nothing written outside OUT, everything
escaped, no traceback. Every case is built here from valid fixtures; no binary junk is committed."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from stbtools.cli.main import app
from stbtools.io.clouds import CompletionPair, write_pair

runner = CliRunner()


def stb(*args):
    return runner.invoke(app, [str(a) for a in args])


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _pairs(folder: Path, names: list[str]) -> Path:
    rng = np.random.default_rng(0)
    for name in names:
        v = rng.normal(size=(893, 3))
        complete = 0.016 * v / np.linalg.norm(v, axis=1, keepdims=True) + [0.0, 0.0, 0.4]
        write_pair(folder / f"{name}.npz", CompletionPair(complete[complete[:, 2] < 0.4][:300], complete, np.eye(4)))
    return folder


# --- --overwrite never destroys another stage's folder or an input ---------------------------------


def test_overwrite_into_the_folder_holding_the_input_is_refused_and_nothing_is_lost(synthetic_frames, tmp_path):
    dataset = tmp_path / "ds"
    assert stb("denoise", synthetic_frames, dataset / "denoised").exit_code == 0
    shutil.copytree(synthetic_frames, dataset / "frames")
    before = _snapshot(dataset)
    result = stb("segment", dataset / "frames", dataset, "--overwrite")
    assert result.exit_code == 2
    assert "holds the input" in result.output
    assert _snapshot(dataset) == before


def test_overwrite_of_the_input_folder_itself_is_refused(synthetic_frames, tmp_path):
    frames = tmp_path / "F"
    assert stb("capture", "convert", synthetic_frames, frames).exit_code == 0
    before = _snapshot(frames)
    result = stb("denoise", frames, frames, "--overwrite")
    assert result.exit_code == 2
    assert "the output folder is the input" in result.output
    assert _snapshot(frames) == before


@pytest.mark.parametrize("command", [("complete", "--method", "none"), ("plan",)])
def test_overwrite_into_another_stages_folder_is_refused(synthetic_frames, tmp_path, command):
    other = tmp_path / "den"
    assert stb("denoise", synthetic_frames, other).exit_code == 0
    before = _snapshot(other)
    source = _pairs(tmp_path / "pairs", ["a"]) if command[0] == "complete" else tmp_path / "scene"
    if command[0] == "plan":
        source.mkdir()
        (source / "scene.json").write_text('{"instances": []}')
    result = stb(command[0], source, other, *command[1:], "--overwrite")
    assert result.exit_code == 2
    assert "holds results of stage 'denoise'" in result.output
    assert _snapshot(other) == before


def test_overwrite_replaces_only_what_the_stage_wrote(tmp_path):
    pairs = _pairs(tmp_path / "pairs", ["a", "b"])
    out = tmp_path / "out"
    assert stb("complete", pairs, out, "--method", "none").exit_code == 0
    (out / "my-notes.txt").write_text("mine")
    (out / "a.ply").write_bytes(b"stale")
    (pairs / "b.npz").unlink()
    result = stb("complete", pairs, out, "--method", "ellipsoid", "--overwrite")
    assert result.exit_code == 0, result.output
    assert (out / "my-notes.txt").read_text() == "mine"
    assert not (out / "b.ply").exists() and not (out / "b.metrics.json").exists()
    assert (out / "a.ply").read_bytes() != b"stale"
    assert json.loads((out / "manifest.json").read_text())["config"]["method"] == "ellipsoid"


# --- nothing is written outside OUT -----------------------------------------------------------------


@pytest.mark.parametrize("name", ["..", "."])
def test_a_frame_named_dot_or_dotdot_is_refused_and_nothing_leaves_out(frames_copy, tmp_path, name):
    for sub, suffix in (("rgb", ".png"), ("depth", ".png"), ("masks", ".png")):
        shutil.copy(frames_copy / sub / f"000000{suffix}", frames_copy / sub / f"{name}{suffix}")
    out = tmp_path / "work" / "seg"
    out.parent.mkdir()
    result = stb("segment", frames_copy, out)
    assert result.exit_code == 1
    assert f"'{name}' cannot name an output" in result.output
    assert sorted(p.name for p in out.parent.iterdir()) == ["seg"]
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == ["000000", "000001", "000002"]
    assert not (out / "instances.json").exists()


def test_two_inputs_with_one_stem_are_named_not_mixed(tmp_path):
    pairs = _pairs(tmp_path / "pairs", ["a"])
    shutil.copy(pairs / "a.npz", pairs / "a.NPZ")
    result = stb("complete", pairs, tmp_path / "out", "--method", "none")
    assert result.exit_code == 2
    assert "two inputs make the sample 'a'" in result.output
    assert "a.NPZ" in result.output and "a.npz" in result.output


def test_split_entries_outside_the_dataset_are_refused(tmp_path):
    pairs = _pairs(tmp_path / "data" / "pairs", ["a", "b", "c"])
    _pairs(tmp_path / "elsewhere", ["x"])
    split = tmp_path / "split.json"
    split.write_text(json.dumps({"train": ["a.npz", "../../elsewhere/x.npz"], "val": ["b.npz"], "test": ["c.npz"]}))
    result = stb("dataset", "export", pairs, tmp_path / "out", "--split", split)
    assert result.exit_code == 2
    assert "points outside its folder" in result.output


# --- the report escapes what it shows -------------------------------------------------------------


def test_a_hostile_sample_name_is_escaped_in_the_report(tmp_path):
    hostile = "<img src=x onerror=alert(1)>"
    pairs = _pairs(tmp_path / "pairs", [hostile, "plain"])
    results = tmp_path / "results"
    assert stb("complete", pairs, results / "none", "--method", "none").exit_code == 0
    result = stb("report", results, tmp_path / "report")
    assert result.exit_code == 0, result.output
    page = (tmp_path / "report" / "index.html").read_text()
    markdown = (tmp_path / "report" / "report.md").read_text()
    assert hostile not in page and hostile not in markdown
    assert "&lt;img src=x onerror=alert(1)&gt;" in page
    assert "&lt;img src=x onerror=alert(1)&gt;" in markdown
