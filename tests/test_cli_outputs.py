"""What the commands say: machine output, exit statuses that gate scripts, splits that are never
empty, and comparisons that say what they compared."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from stbtools.cli.main import app
from stbtools.io.clouds import CompletionPair, write_pair
from stbtools.synth.dataset import DatasetConfig, split_scenes

runner = CliRunner()


def stb(*args):
    return runner.invoke(app, [str(a) for a in args])


def _pairs(folder: Path, names: list[str], shift: float = 0.0) -> Path:
    for k, name in enumerate(names):
        v = np.random.default_rng(k).normal(size=(893, 3))
        complete = 0.016 * v / np.linalg.norm(v, axis=1, keepdims=True) + [shift, 0.0, 0.4]
        write_pair(folder / f"{name}.npz", CompletionPair(complete[complete[:, 2] < 0.4][:300], complete, np.eye(4)))
    return folder


@pytest.mark.parametrize("count", [3, 4, 5, 7, 10, 20, 101])
def test_no_split_asked_for_is_empty_and_the_fractions_hold(count):
    splits = Counter(split_scenes(count, 3, DatasetConfig()))
    assert set(splits) == {"train", "val", "test"} and sum(splits.values()) == count
    assert abs(splits["train"] - 0.8 * count) <= 1.5 and splits == Counter(split_scenes(count, 3, DatasetConfig()))


def test_a_split_given_no_share_stays_empty():
    assert set(split_scenes(5, 0, DatasetConfig(train_fraction=0.0, val_fraction=0.0))) == {"test"}


def test_dataset_commands_print_json(tmp_path):
    pairs = _pairs(tmp_path / "pairs", [f"p{k}" for k in range(6)])
    stats = stb("dataset", "stats", pairs, "--json")
    assert stats.exit_code == 0 and json.loads(stats.stdout)["pairs"] == 6
    split = stb(
        "dataset", "split", pairs, tmp_path / "split.json", "--json", "--val-fraction", "0.2", "--test-fraction", "0.2"
    )
    assert split.exit_code == 0 and json.loads(split.stdout) == json.loads((tmp_path / "split.json").read_text())
    assert stb("complete", pairs, tmp_path / "done", "--method", "none").exit_code == 0
    valid = stb("dataset", "validate", tmp_path / "done", "--json")
    assert valid.exit_code == 0 and json.loads(valid.stdout)["problems"] == []


def test_export_keeps_the_folders_split_unless_told_to_resplit(tmp_path):
    source = tmp_path / "published"
    _pairs(source / "train", [f"t{k}" for k in range(8)])
    _pairs(source / "test", ["x0", "x1"], shift=0.2)
    assert stb("dataset", "export", source, tmp_path / "kept").exit_code == 0
    kept = sorted(p.name for p in (tmp_path / "kept" / "test").glob("*.npz"))
    assert kept == ["processed_dataset_0.npz", "processed_dataset_1.npz"]  # the names PointAttN reads
    result = stb("dataset", "export", source, tmp_path / "resplit", "--resplit")
    assert result.exit_code == 0, result.output
    split = json.loads((tmp_path / "resplit" / "split.json").read_text())
    assert sum(len(split[s]) for s in ("train", "val", "test")) == 10 and split["test"] != [
        "test/x0.npz",
        "test/x1.npz",
    ]


def test_annotate_check_json_and_fail_on_flag(tmp_path):
    pairs = _pairs(tmp_path / "labels", ["good"])
    v = np.random.default_rng(9).normal(size=(893, 3))
    complete = 0.016 * v / np.linalg.norm(v, axis=1, keepdims=True) + [0.0, 0.0, 0.4]
    write_pair(
        pairs / "off.npz", CompletionPair(complete[complete[:, 2] < 0.4][:300] + [0.01, 0, 0], complete, np.eye(4))
    )
    result = stb("annotate", "check", pairs, tmp_path / "qa", "--json")
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["flagged"] == ["off"]
    gated = stb("annotate", "check", pairs, tmp_path / "qa", "--fail-on-flag")
    assert gated.exit_code == 1 and "1 of 2 flagged" in gated.stdout
    assert f"next: decide in {tmp_path / 'qa' / 'review.html'}" in " ".join(gated.stdout.split())


def test_a_summary_ends_with_where_to_look_next(tmp_path):
    pairs = _pairs(tmp_path / "pairs", ["a", "b"])
    completed = stb("complete", pairs, tmp_path / "done", "--method", "none")
    assert completed.exit_code == 0, completed.output
    assert "next: stbtools view INPUT PICTURES --completed" in " ".join(completed.stdout.split())
    exported = stb("dataset", "export", pairs, tmp_path / "exported")
    assert exported.stdout.rstrip().splitlines()[-1].startswith("next: train on")


def test_a_baseline_is_compared_on_the_samples_both_have(tmp_path):
    now = _pairs(tmp_path / "now", ["a", "b", "c"])
    before = _pairs(tmp_path / "before", ["a", "b"])
    assert stb("complete", now, tmp_path / "r1" / "none", "--method", "none").exit_code == 0
    assert stb("complete", before, tmp_path / "r0" / "none", "--method", "none").exit_code == 0
    result = stb("report", tmp_path / "r1", tmp_path / "rep", "--baseline", tmp_path / "r0")
    assert result.exit_code == 0, result.output
    assert "compared on the 2 samples both folders have; 1 in one only were left out" in " ".join(result.output.split())
    entry = json.loads((tmp_path / "rep" / "report.json").read_text())["baseline"]["completion"][0]
    assert entry["shared_samples"] == 2 and entry["left_out"] == 1 and entry["cd_l1_mm"]["delta"] == pytest.approx(0.0)


def test_segment_takes_rgb_images_without_depth(tmp_path):
    from test_colour_segment import drawn_scene

    from stbtools.io.images import read_image, write_png

    images = tmp_path / "images"
    rgb, berries, _ = drawn_scene()
    write_png(images / "berries.png", rgb)
    write_png(images / "wall.png", np.full((480, 640, 3), 150, np.uint8))  # a frame without a berry
    result = stb("segment", images, tmp_path / "out")
    assert result.exit_code == 0, result.output
    text = " ".join(result.stdout.split())
    assert "3 ripe and 2 unripe berries kept; 1 frame without a berry" in text and "no depth" in text
    doc = json.loads((tmp_path / "out" / "berries" / "instances.json").read_text())
    assert doc["depth"] is False and len(doc["instances"]) == len(berries)
    ids = read_image(tmp_path / "out" / "berries" / "masks.png", color=False)
    for instance in doc["instances"]:
        x, y, w, h = instance["bbox_px"]
        assert (ids == instance["id"]).sum() == instance["area_px"] and (
            ids[y : y + h, x : x + w] == instance["id"]
        ).any()
    assert (tmp_path / "out" / "wall" / "overlay.png").is_file()
    assert json.loads((tmp_path / "out" / "wall" / "instances.json").read_text())["instances"] == []
    completed = stb("complete", tmp_path / "out", tmp_path / "completed")
    assert completed.exit_code != 0 and "RGB image without depth" in completed.output


def test_view_colours_by_sigma_only_where_the_completion_has_one(tmp_path):
    pairs = _pairs(tmp_path / "pairs", ["a"])
    assert stb("complete", pairs, tmp_path / "plain", "--method", "none").exit_code == 0
    refused = stb("view", pairs, tmp_path / "pictures", "--completed", tmp_path / "plain", "--colour", "sigma")
    assert refused.exit_code == 1 and "carries no sigma" in refused.output
    from stbtools.io.clouds import read_cloud, write_ply
    from stbtools.types import Cloud

    points = read_cloud(tmp_path / "plain" / "a.ply").points
    write_ply(tmp_path / "sure" / "a.ply", Cloud(points, sigma_mm=np.linspace(0.5, 4.0, len(points))))
    shown = stb("view", pairs, tmp_path / "sigma", "--completed", tmp_path / "sure", "--colour", "sigma")
    assert shown.exit_code == 0, shown.output
    assert (tmp_path / "sigma" / "a.png").stat().st_size > 10_000
