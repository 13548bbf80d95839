"""`stbtools dataset`: validate against the manifest, split by berry, statistics, export."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial import ConvexHull, cKDTree
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from stbtools.cli.dataset import app
from stbtools.complete import CompleteConfig
from stbtools.complete.run import complete_folder
from stbtools.dataset import ExportConfig, export_folder, published_names, split_pairs, stats
from stbtools.io.clouds import CompletionPair, read_pair, write_npz, write_pair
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


def pointattn_files(root: Path, split: str) -> list[dict[str, np.ndarray]]:
    """PointAttN's PCDDataset (the published strawberry code), as it finds and reads pairs: every
    ``processed_dataset_*`` file of the split's folder, through ``numpy.load``; its ``src_pcd`` is
    the input and ``model_pcd_transformed`` the target."""
    names = sorted(n for n in os.listdir(root / split) if n.startswith("processed_dataset_") and n.endswith(".npz"))
    loaded = []
    for name in names:
        with np.load(root / split / name) as data:
            loaded.append({k: data[k] for k in data.files})
            assert data["src_pcd"].ndim == 2 and data["model_pcd_transformed"].shape[1] == 3
    return loaded


def pcn_samples(root: Path, subset: str) -> list[tuple[list[np.ndarray], np.ndarray]]:
    """PoinTr's PCNDataset: the models of PCN.json's ``subset``, each with ``n_renderings`` partial
    views (8 in train, view 00 elsewhere) and its complete cloud, read with Open3D."""
    categories = json.loads((root / "PCN.json").read_text())
    renderings = 8 if subset == "train" else 1
    out = []
    for category in categories:
        for model in category[subset]:
            folder = root / subset / "partial" / category["taxonomy_id"] / model
            views = [
                np.asarray(o3d.io.read_point_cloud(str(folder / f"{i:02d}.pcd")).points) for i in range(renderings)
            ]
            complete = root / subset / "complete" / category["taxonomy_id"] / f"{model}.pcd"
            out.append((views, np.asarray(o3d.io.read_point_cloud(str(complete)).points)))
    return out


def test_export_npz_is_read_by_pointattn_and_keeps_each_pair(pairs, tmp_path):
    split = split_pairs(pairs, 0.2, 0.2, seed=0)
    split_file = tmp_path / "split.json"
    split_file.write_text(json.dumps(as_json_value(split)))
    outcomes = export_folder(pairs, tmp_path / "npz", ExportConfig("npz", str(split_file)))
    assert [o.status for o in outcomes] == ["done"] * 30
    name = split.test[0]  # train/processed_dataset_<n>.npz: a published name, so it is kept
    exported = read_pair(tmp_path / "npz" / "test" / Path(name).name)
    original = read_pair(pairs / name)
    assert np.array_equal(exported.partial, original.partial) and np.array_equal(exported.transform, original.transform)
    assert [len(pointattn_files(tmp_path / "npz", s)) for s in ("train", "val", "test")] == [
        len(getattr(split, s)) for s in ("train", "val", "test")
    ]
    assert runner.invoke(app, ["validate", str(tmp_path / "npz")]).exit_code == 0  # logged like every stage


def test_export_npz_names_and_keeps_simulated_pairs_as_they_are(tmp_path):
    """Pairs named otherwise (synth's scene_<n>_<berry>) become processed_dataset_<n>, numbered on
    from the published names in the split, with every array as stored: the simulated files'
    template and normals, and their (3, 4) transform."""
    rng = np.random.default_rng(1)
    source = tmp_path / "sim" / "train"
    arrays = {}
    for stem in ("processed_dataset_7", "scene_0000_001", "scene_0000_002"):
        arrays[stem] = {
            "src_pcd": rng.normal(size=(512, 3)),
            "src_pcd_normal": rng.normal(size=(512, 3)),
            "model_pcd": rng.normal(size=(893, 3)),
            "model_pcd_normal": rng.normal(size=(893, 3)),
            "model_pcd_transformed": rng.normal(size=(893, 3)),
            "transform_gt": rng.normal(size=(3, 4)),
        }
        write_npz(source / f"{stem}.npz", arrays[stem])
    export_folder(tmp_path / "sim", tmp_path / "out")
    loaded = pointattn_files(tmp_path / "out", "train")
    assert sorted(p.name for p in (tmp_path / "out" / "train").iterdir()) == [
        "processed_dataset_7.npz",
        "processed_dataset_8.npz",
        "processed_dataset_9.npz",
    ]
    for stem, name in (("processed_dataset_7", 0), ("scene_0000_001", 1), ("scene_0000_002", 2)):
        assert sorted(loaded[name]) == sorted(arrays[stem])
        for key, value in arrays[stem].items():
            np.testing.assert_array_equal(loaded[name][key], value)
    assert loaded[0]["transform_gt"].shape == (3, 4)
    assert published_names(["processed_dataset_3", "a", "processed_dataset_x"]) == [
        "processed_dataset_3",
        "processed_dataset_4",
        "processed_dataset_5",
    ]


def test_export_pcn_is_read_by_pointrs_loader(pairs, tmp_path):
    split = {
        "train": [f"train/processed_dataset_{i}.npz" for i in (0, 3)],
        "val": [],
        "test": ["train/processed_dataset_6.npz"],
    }
    split_file = tmp_path / "split.json"
    split_file.write_text(json.dumps(split))
    outcomes = export_folder(pairs, tmp_path / "pcn", ExportConfig("pcn", str(split_file)))
    assert [o.status for o in outcomes] == ["done"] * 3
    train = pcn_samples(tmp_path / "pcn", "train")
    assert len(train) == 2 and len(pcn_samples(tmp_path / "pcn", "test")) == 1
    for (views, complete), rel in zip(train, split["train"]):
        original = read_pair(pairs / rel)
        assert len(views) == 8 and complete.shape == (16384, 3)
        np.testing.assert_allclose(views[0], original.partial, atol=1e-7)  # 00.pcd: the pair's own partial
        hull = ConvexHull(original.complete)  # the truth's surface here: the fixture's berries are blobs

        def off_hull(points: np.ndarray, hull: ConvexHull = hull) -> np.ndarray:
            return np.abs((points @ hull.equations[:, :3].T + hull.equations[:, 3]).max(axis=1))

        for view in views[1:]:  # the simulated views lie on the truth, each seeing another side
            assert len(view) == 512 and np.median(off_hull(view)) < 0.002
        sides = [np.mean(v - original.complete.mean(axis=0), axis=0) for v in views[1:]]
        assert min(np.linalg.norm(a - b) for i, a in enumerate(sides) for b in sides[i + 1 :]) > 1e-3
        assert off_hull(complete).max() < 1e-6  # float32 of points on the hull
        assert cKDTree(complete).query(original.complete[hull.vertices])[0].max() < 0.005  # all of it covered
    taxonomy = json.loads((tmp_path / "pcn" / "PCN.json").read_text())
    assert taxonomy[0]["test"] == ["processed_dataset_6"]


def test_export_of_published_pairs_feeds_both_loaders(seed_data, tmp_path):
    split = {"train": ["train/processed_dataset_5.npz"], "val": [], "test": ["test/processed_dataset_757.npz"]}
    split_file = tmp_path / "split.json"
    split_file.write_text(json.dumps(split))
    export_folder(seed_data, tmp_path / "npz", ExportConfig("npz", str(split_file)))
    simulated = pointattn_files(tmp_path / "npz", "train")
    assert len(simulated) == 1 and simulated[0]["transform_gt"].shape == (3, 4)
    assert sorted(simulated[0]) == sorted(np.load(seed_data / "train" / "processed_dataset_5.npz").files)
    assert len(pointattn_files(tmp_path / "npz", "test")) == 1
    export_folder(seed_data, tmp_path / "pcn", ExportConfig("pcn", str(split_file)))
    ((views, complete),) = pcn_samples(tmp_path / "pcn", "train")
    assert len(views) == 8 and complete.shape == (16384, 3)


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
