"""Point-cloud files: exact round trips, foreign writers, published pairs, and broken files."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from stbtools.errors import InputError
from stbtools.io.clouds import CLOUD_SUFFIXES, CompletionPair, read_cloud, read_pair, write_cloud, write_pair, write_ply
from stbtools.types import Cloud


@pytest.fixture
def cloud() -> Cloud:
    rng = np.random.default_rng(3)
    points = rng.normal(0, 0.02, (500, 3)) + [0, 0, 0.4]
    normals = rng.normal(size=(500, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return Cloud(points, rng.integers(0, 256, (500, 3)), normals)


def test_ply_round_trip_keeps_float32_points_colours_normals(cloud, tmp_path):
    write_ply(tmp_path / "c.ply", cloud)
    back = read_cloud(tmp_path / "c.ply")
    np.testing.assert_array_equal(back.points, cloud.points.astype(np.float32))
    np.testing.assert_array_equal(back.colors, cloud.colors)
    np.testing.assert_allclose(back.normals, cloud.normals, atol=1e-7)


# What each suffix keeps of a cloud with every field: points (at which precision), colours, normals, sigma.
KEEPS = {
    ".ply": (np.float32, True, True, True),
    ".pcd": (np.float32, True, True, True),
    ".xyz": (np.float64, False, False, False),
    ".npz": (np.float64, False, False, True),
}


@pytest.mark.parametrize("suffix", [*CLOUD_SUFFIXES, ".PCD"])
def test_write_cloud_round_trips_what_each_format_holds(cloud, tmp_path, suffix):
    sigma = np.linspace(0.1, 3.0, len(cloud))
    full = Cloud(cloud.points, cloud.colors, cloud.normals, sigma)
    write_cloud(tmp_path / f"c{suffix}", full)
    back = read_cloud(tmp_path / f"c{suffix}")
    precision, colours, normals, sigmas = KEEPS[suffix.lower()]
    np.testing.assert_array_equal(back.points, full.points.astype(precision))
    if colours:
        np.testing.assert_array_equal(back.colors, full.colors)
    else:
        assert back.colors is None
    if normals:
        np.testing.assert_array_equal(back.normals, full.normals.astype(np.float32))
    else:
        assert back.normals is None
    if sigmas:
        np.testing.assert_allclose(back.sigma_mm, sigma, rtol=1e-7)
    else:
        assert back.sigma_mm is None


def test_write_cloud_pcd_of_points_is_the_plain_xyz_layout_open3d_reads(cloud, tmp_path):
    write_cloud(tmp_path / "c.pcd", Cloud(cloud.points))
    data = (tmp_path / "c.pcd").read_bytes()
    assert b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n" in data
    assert len(data.split(b"DATA binary\n", 1)[1]) == 12 * len(cloud)
    theirs = o3d.io.read_point_cloud(str(tmp_path / "c.pcd"))
    np.testing.assert_array_equal(np.asarray(theirs.points), cloud.points.astype(np.float32))


def test_write_cloud_packs_colour_as_pcl_does(tmp_path):
    write_cloud(tmp_path / "c.pcd", Cloud(np.zeros((1, 3)), np.array([[1, 2, 3]])))
    packed = np.frombuffer((tmp_path / "c.pcd").read_bytes()[-4:], "<u4")[0]
    assert packed == (1 << 16) | (2 << 8) | 3


@pytest.mark.parametrize("name", ["c.obj", "c"])
def test_write_cloud_refuses_an_unknown_suffix(cloud, tmp_path, name):
    with pytest.raises(InputError, match="unknown point-cloud format"):
        write_cloud(tmp_path / name, cloud)
    assert not (tmp_path / name).exists()


def test_ply_written_by_us_is_read_by_open3d(cloud, tmp_path):
    write_ply(tmp_path / "c.ply", cloud)
    theirs = o3d.io.read_point_cloud(str(tmp_path / "c.ply"))
    np.testing.assert_allclose(np.asarray(theirs.points), cloud.points, atol=1e-8)
    np.testing.assert_allclose(np.asarray(theirs.colors) * 255, cloud.colors, atol=0.5)


@pytest.mark.parametrize(
    "suffix,ascii_", [(".ply", True), (".ply", False), (".pcd", True), (".pcd", False), (".xyz", True)]
)
def test_files_written_by_open3d_read_back(cloud, tmp_path, suffix, ascii_):
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.points))
    if suffix != ".xyz":
        pc.colors = o3d.utility.Vector3dVector(cloud.colors / 255.0)
    path = tmp_path / f"c{suffix}"
    assert o3d.io.write_point_cloud(str(path), pc, write_ascii=ascii_)
    back = read_cloud(path)
    tolerance = 1e-6 if ascii_ else 1e-12
    np.testing.assert_allclose(back.points, cloud.points, atol=tolerance)
    if suffix != ".xyz":
        np.testing.assert_array_equal(back.colors, cloud.colors)


def test_real_scan_reads_with_its_header_count(seed_data):
    path = seed_data / "real-scans" / "segmented_0000.ply"
    assert len(read_cloud(path)) == 3625
    np.testing.assert_allclose(read_cloud(path).points, np.asarray(o3d.io.read_point_cloud(str(path)).points))


def test_published_pairs_read_both_transform_shapes(seed_data):
    real = read_pair(seed_data / "test" / "processed_dataset_757.npz")
    copy = read_pair(seed_data / "test" / "processed_dataset_758.npz")
    sim = read_pair(seed_data / "train" / "processed_dataset_5.npz")
    template = np.loadtxt(seed_data / "template" / "strawberry_fruit.xyz")
    for pair in (real, copy, sim):
        assert pair.partial.shape == (512, 3) and pair.complete.shape == (893, 3)
        assert pair.transform.shape == (4, 4) and np.array_equal(pair.transform[3], [0, 0, 0, 1])
    moved = template @ real.transform[:3, :3].T + real.transform[:3, 3]
    np.testing.assert_allclose(moved, real.complete, atol=1e-9)
    # A translated copy keeps its original's transform: rotation right, translation stale.
    offset = copy.complete - template @ copy.transform[:3, :3].T
    np.testing.assert_allclose(offset, offset.mean(axis=0) + np.zeros_like(offset), atol=1e-9)
    assert np.linalg.norm(offset.mean(axis=0) - copy.transform[:3, 3]) > 0.1


def test_pair_round_trip_is_exact_and_byte_deterministic(cloud, tmp_path):
    pair = CompletionPair(cloud.points[:512], cloud.points, np.eye(4))
    write_pair(tmp_path / "a.npz", pair)
    write_pair(tmp_path / "b.npz", pair)
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    back = read_pair(tmp_path / "a.npz")
    np.testing.assert_array_equal(back.partial, pair.partial)
    np.testing.assert_array_equal(back.complete, pair.complete)
    with np.load(tmp_path / "a.npz") as archive:  # plain numpy reads it, as the published code does
        assert sorted(archive) == ["model_pcd_transformed", "src_pcd", "transform_gt"]


def test_truncated_ply_names_the_file(cloud, tmp_path):
    path = tmp_path / "c.ply"
    write_ply(path, cloud)
    path.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(InputError, match="truncated PLY") as err:
        read_cloud(path)
    assert err.value.path == path


@pytest.mark.parametrize(
    "name,content,message",
    [
        ("a.ply", b"not a ply", "not a PLY"),
        ("a.pcd", b"# only a comment\n", "no DATA"),
        ("a.xyz", b"1 2\n3 4\n", "at least 3 columns"),
        ("a.npz", b"PK garbage", "malformed"),
        ("a.obj", b"v 0 0 0\n", "unknown point-cloud format"),
    ],
)
def test_malformed_files_fail_clearly(tmp_path, name, content, message):
    (tmp_path / name).write_bytes(content)
    with pytest.raises(InputError, match=message) as err:
        read_cloud(tmp_path / name)
    assert err.value.path.name == name


def test_nan_points_are_refused(tmp_path):
    (tmp_path / "n.xyz").write_text("0 0 0.4\nnan 0 0.4\n")
    with pytest.raises(InputError, match="1 of 2 points are NaN"):
        read_cloud(tmp_path / "n.xyz")


def test_pair_with_wrong_shapes_is_refused(tmp_path):
    np.savez(tmp_path / "p.npz", src_pcd=np.zeros((10, 2)))
    with pytest.raises(InputError, match=r"'src_pcd' has shape \(10, 2\)"):
        read_pair(tmp_path / "p.npz")
    np.savez(tmp_path / "q.npz", other=np.zeros((10, 3)))
    with pytest.raises(InputError, match="no 'src_pcd'"):
        read_pair(tmp_path / "q.npz")
