"""`stbtools dataset`: validate against the manifest, split by berry, statistics, export."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from stbtools.cli.dataset import app
from stbtools.complete import CompleteConfig
from stbtools.complete.run import complete_folder
from stbtools.dataset import ExportConfig, export_folder, split_pairs, stats
from stbtools.io.clouds import CompletionPair, read_cloud, read_pair, write_pair
from stbtools.io.documents import as_json_value

runner = CliRunner()


@pytest.fixture(scope="module")
def pairs(tmp_path_factory) -> Path:
    """Ten berries, each saved three times translated (as the published labels are): 30 pairs."""
    folder = tmp_path_factory.mktemp("pairs") / "train"
    rng = np.random.default_rng(0)
    for berry in range(10):
        rotation = Rotation.random(random_state=berry).as_matrix()
        shape = rng.normal(size=(600, 3)) * [0.016, 0.02, 0.016]
        for copy in range(3):
            pose = np.eye(4)
            pose[:3, :3], pose[:3, 3] = rotation, [0.01 * copy, 0.0, 0.4]
            complete = shape @ rotation.T + pose[:3, 3]
            write_pair(
                folder / f"processed_dataset_{berry * 3 + copy}.npz", CompletionPair(complete[:512], complete, pose)
            )
    return folder.parent


def _berry(name: str) -> int:
    return int(name.rsplit("_", 1)[1].removesuffix(".npz")) // 3


def test_split_keeps_translated_copies_together_and_is_seeded(pairs):
    split = split_pairs(pairs, 0.2, 0.2, seed=4)
    assert split.berries == 10
    sides = {s: {_berry(n) for n in getattr(split, s)} for s in ("train", "val", "test")}
    assert sum(map(len, sides.values())) == 10  # no berry on two sides
    assert (len(sides["val"]), len(sides["test"])) == (2, 2)
    assert all(len(getattr(split, s)) == 3 * len(sides[s]) for s in sides)
    assert split_pairs(pairs, 0.2, 0.2, seed=4) == split != split_pairs(pairs, 0.2, 0.2, seed=5)


def test_stats_counts_pairs_and_berries(pairs):
    doc = stats(pairs)
    assert (doc["pairs"], doc["berries"]) == (30, 10)
    assert doc["statistics"]["unique_points"]["median"] == 512


def test_export_npz_and_pcn_round_trip(pairs, tmp_path):
    split = split_pairs(pairs, 0.2, 0.2, seed=0)
    split_file = tmp_path / "split.json"
    split_file.write_text(json.dumps(as_json_value(split)))
    outcomes = export_folder(pairs, tmp_path / "npz", ExportConfig("npz", str(split_file)))
    assert [o.status for o in outcomes] == ["done"] * 30
    name = split.test[0]  # train/processed_dataset_<n>.npz: the stem is unique, so it is the name
    exported = read_pair(tmp_path / "npz" / "test" / Path(name).name)
    original = read_pair(pairs / name)
    assert np.array_equal(exported.partial, original.partial) and np.array_equal(exported.transform, original.transform)
    export_folder(pairs, tmp_path / "pcn", ExportConfig("pcn", str(split_file)))
    model = Path(name).stem
    partial = read_cloud(tmp_path / "pcn" / "test" / "partial" / "strawberry" / model / "00.pcd").points
    complete = read_cloud(tmp_path / "pcn" / "test" / "complete" / "strawberry" / f"{model}.pcd").points
    assert np.allclose(partial, original.partial, atol=1e-7) and np.allclose(complete, original.complete, atol=1e-7)
    taxonomy = json.loads((tmp_path / "pcn" / "PCN.json").read_text())
    assert taxonomy[0]["test"] == [Path(n).stem for n in split.test]
    assert runner.invoke(app, ["validate", str(tmp_path / "npz")]).exit_code == 0  # logged like every stage


def test_export_keeps_a_folders_own_split_and_names(tmp_path):
    source = tmp_path / "published"
    for split, stems in (
        ("train", ["processed_dataset_757", "processed_dataset_8"]),
        ("test", ["processed_dataset_757"]),
    ):
        for stem in stems:
            complete = np.random.default_rng(len(stem)).normal(size=(50, 3)) * 0.01 + [0, 0, 0.4]
            write_pair(source / split / f"{stem}.npz", CompletionPair(complete[:20], complete, np.eye(4)))
    export_folder(source, tmp_path / "out")
    assert sorted(str(p.relative_to(tmp_path / "out")) for p in (tmp_path / "out").rglob("*.npz")) == [
        "test/processed_dataset_757.npz",
        "train/processed_dataset_757.npz",
        "train/processed_dataset_8.npz",
    ]
    assert json.loads((tmp_path / "out" / "split.json").read_text())["test"] == ["test/processed_dataset_757.npz"]


def test_validate_finds_missing_corrupt_and_changed_files(pairs, tmp_path):
    out = tmp_path / "done"
    complete_folder(pairs / "train", out, CompleteConfig("none"))
    ok = runner.invoke(app, ["validate", str(out)])
    assert ok.exit_code == 0 and "60 files checked, 0 problems" in ok.output
    (out / "processed_dataset_0.ply").unlink()
    metrics = out / "processed_dataset_1.metrics.json"
    metrics.write_bytes(metrics.read_bytes().replace(b"cd_l1_mm", b"cd_l9_mm"))  # same size, other bytes
    cloud = out / "processed_dataset_2.ply"
    cloud.write_bytes(cloud.read_bytes()[:-12])
    result = runner.invoke(app, ["validate", str(out)])
    assert result.exit_code == 1
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert errors == [
        f"error: {out / 'processed_dataset_0.ply'}: missing",
        f"error: {out / 'processed_dataset_1.metrics.json'}: sha256 differs from the manifest (changed since written)",
        f"error: {cloud}: size {cloud.stat().st_size} bytes, manifest says {cloud.stat().st_size + 12}",
    ]


def test_cli_split_and_bad_folder(pairs, tmp_path):
    result = runner.invoke(
        app,
        [
            "split",
            str(pairs),
            str(tmp_path / "split.json"),
            "--seed",
            "4",
            "--val-fraction",
            "0.2",
            "--test-fraction",
            "0.2",
        ],
    )
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "split.json").read_text()) == as_json_value(split_pairs(pairs, 0.2, 0.2, seed=4))
    bad = runner.invoke(app, ["validate", str(tmp_path)])
    assert bad.exit_code == 2
    assert f"error: {tmp_path}: no manifest.json and batch-log.jsonl: not an stbtools dataset folder" in bad.output
