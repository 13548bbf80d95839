"""`synth occlude`: seeded, view-consistent extra occlusion that leaves the ground truth alone."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from stbtools.cli.synth import app
from stbtools.io.clouds import CompletionPair, read_cloud, read_pair, write_pair, write_ply
from stbtools.synth.occlude import occluded
from stbtools.types import Cloud

runner = CliRunner()


def _hemisphere(n: int = 512, seed: int = 0) -> np.ndarray:
    """The visible half of a 15 mm sphere 0.4 m in front of the camera."""
    v = np.random.default_rng(seed).normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v[:, 2] = -np.abs(v[:, 2])
    return 0.015 * v + [0.01, -0.02, 0.4]


def test_the_hidden_points_are_exactly_those_behind_a_disc():
    points = _hemisphere()
    keep = occluded(points, 0.25, np.random.default_rng(3))
    assert (~keep).sum() == 128
    image = points[:, :2] / points[:, 2:]
    hidden = image[~keep]
    # A disc: some centre (the drawn point, hidden itself) has every hidden point nearer than every kept point.
    assert any(
        np.linalg.norm(hidden - c, axis=1).max() <= np.linalg.norm(image[keep] - c, axis=1).min() for c in hidden
    )
    assert (occluded(points, 0.25, np.random.default_rng(3)) == keep).all()
    assert (occluded(points, 0.25, np.random.default_rng(4)) != keep).any()


def test_cli_occludes_pairs_and_plys_keeping_the_ground_truth(tmp_path):
    src = tmp_path / "in"
    gt = _hemisphere(893, seed=1)
    transform = np.eye(4)
    transform[:3, 3] = [0.01, -0.02, 0.4]
    write_pair(src / "a.npz", CompletionPair(_hemisphere(), gt, transform))
    write_ply(src / "b.ply", Cloud(_hemisphere(300, seed=2)))
    out = tmp_path / "out"
    result = runner.invoke(app, ["occlude", str(src), str(out), "--coverage", "0.1,0.4", "--seed", "9"])
    assert result.exit_code == 0, result.output
    for coverage, left in (("0.10", 461), ("0.40", 307)):
        pair = read_pair(out / f"coverage_{coverage}" / "a.npz")
        assert len(pair.partial) == left
        np.testing.assert_array_equal(pair.complete, gt)
        np.testing.assert_array_equal(pair.transform, transform)
    assert len(read_cloud(out / "coverage_0.40" / "b.ply")) == 180
    again = tmp_path / "again"
    assert runner.invoke(app, ["occlude", str(src), str(again), "--coverage", "0.1,0.4", "--seed", "9"]).exit_code == 0
    assert (again / "coverage_0.40" / "a.npz").read_bytes() == (out / "coverage_0.40" / "a.npz").read_bytes()


@pytest.mark.parametrize("coverage", ["1.0", "x", "-0.1"])
def test_bad_coverage_is_one_line(tmp_path, coverage):
    write_ply(tmp_path / "b.ply", Cloud(_hemisphere()))
    result = runner.invoke(app, ["occlude", str(tmp_path / "b.ply"), str(tmp_path / "out"), "--coverage", coverage])
    assert result.exit_code == 2 and "error: coverage" in result.output
    assert not (tmp_path / "out").exists()


def test_real_published_pairs(seed_data, tmp_path):
    # 758 is a translated copy (the camera is not at the origin): the view falls back to the thinnest axis.
    files = [seed_data / "test" / f"processed_dataset_{n}.npz" for n in (757, 758)]
    for f in files:
        (tmp_path / "in").mkdir(exist_ok=True)
        (tmp_path / "in" / f.name).write_bytes(f.read_bytes())
    result = runner.invoke(app, ["occlude", str(tmp_path / "in"), str(tmp_path / "out"), "--coverage", "0.3"])
    assert result.exit_code == 0, result.output
    for f in files:
        original, occ = read_pair(f), read_pair(tmp_path / "out" / "coverage_0.30" / f.name)
        assert len(occ.partial) == len(original.partial) - round(0.3 * len(original.partial))
        np.testing.assert_array_equal(occ.complete, original.complete)
