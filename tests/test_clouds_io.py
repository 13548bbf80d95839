"""Point-cloud files: exact round trips, foreign writers, published pairs, and broken files."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from stbtools.align import load_template
from stbtools.errors import InputError
from stbtools.io.clouds import (
    CompletionPair,
    ply_element_counts,
    read_cloud,
    read_cloud_file,
    read_pair,
    write_cloud,
    write_pair,
    write_ply,
)
from stbtools.io.meshes import is_mesh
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


@pytest.mark.parametrize("suffix", [*KEEPS, ".PCD"])  # the formats written (all of CLOUD_SUFFIXES are read)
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


def test_infinite_points_are_refused_and_nan_points_dropped(tmp_path):
    (tmp_path / "n.xyz").write_text("0 0 0.4\ninf 0 0.4\n")
    with pytest.raises(InputError, match="1 of 2 points are infinite"):
        read_cloud(tmp_path / "n.xyz")
    (tmp_path / "n.xyz").write_text("0 0 0.4\nnan 0 0.4\n")
    assert read_cloud_file(tmp_path / "n.xyz").note.startswith("dropped 1 of 2 points with NaN")


def test_pair_with_wrong_shapes_is_refused(tmp_path):
    np.savez(tmp_path / "p.npz", src_pcd=np.zeros((10, 2)))
    with pytest.raises(InputError, match=r"'src_pcd' has shape \(10, 2\)"):
        read_pair(tmp_path / "p.npz")
    np.savez(tmp_path / "q.npz", other=np.zeros((10, 3)))
    with pytest.raises(InputError, match="no 'src_pcd'"):
        read_pair(tmp_path / "q.npz")


# --- what the field's writers produce --------------------------------------------------------------


def _ply(path, props: list[tuple[str, str, str]], rows: np.ndarray, extra_header: str = "") -> None:
    """A binary little-endian PLY as plyfile writes it: ``props`` (name, PLY type, numpy type)."""
    header = f"ply\nformat binary_little_endian 1.0\n{extra_header}element vertex {len(rows)}\n"
    header += "".join(f"property {t} {n}\n" for n, t, _ in props) + "end_header\n"
    table = np.empty(len(rows), dtype=[(n, "<" + d) for n, _, d in props])
    for i, (n, _, _) in enumerate(props):
        table[n] = rows[:, i]
    path.write_bytes(header.encode() + table.tobytes())


_XYZ = [("x", "float", "f4"), ("y", "float", "f4"), ("z", "float", "f4")]


@pytest.mark.parametrize(
    "kind,numpy_type,values,expected",
    [
        ("ushort", "u2", [65535, 32768, 0], [255, 128, 0]),  # 16-bit colours scale by 257, never wrap
        ("float", "f4", [255.0, 128.0, 0.0], [255, 128, 0]),  # floats of 0 to 255 are not clipped
        ("float", "f4", [1.0, 0.5, 0.0], [255, 128, 0]),  # floats of 0 to 1, as Open3D's colours
        ("uchar", "u1", [255, 128, 0], [255, 128, 0]),
        ("int", "i4", [255, 128, 0], [255, 128, 0]),  # a widened 8-bit colour
    ],
)
def test_ply_colours_scale_by_their_type(tmp_path, kind, numpy_type, values, expected):
    props = _XYZ + [(c, kind, numpy_type) for c in ("red", "green", "blue")]
    _ply(tmp_path / "c.ply", props, np.array([[0.0, 0.0, 0.4, *values], [0.0, 0.01, 0.4, 0, 0, 0]]))
    np.testing.assert_array_equal(read_cloud(tmp_path / "c.ply").colors, [expected, [0, 0, 0]])


@pytest.mark.parametrize(
    "kind,numpy_type,value,message",
    [
        ("float", "f4", 300.0, "float colours span 0 to 300; expected 0 to 1 or 0 to 255"),
        ("float", "f4", -0.5, "float colours span -0.5 to 0"),
        ("uint", "u4", 1000, "uint32 colours span 0 to 1000; expected 0 to 255"),
    ],
)
def test_ply_colours_out_of_their_range_are_refused(tmp_path, kind, numpy_type, value, message):
    props = _XYZ + [(c, kind, numpy_type) for c in ("red", "green", "blue")]
    _ply(tmp_path / "c.ply", props, np.array([[0.0, 0.0, 0.4, value, 0, 0]]))
    with pytest.raises(InputError, match=message):
        read_cloud(tmp_path / "c.ply")


def test_binary_ply_whose_body_does_not_match_its_header_is_refused(tmp_path):
    """pcl_pcd2ply on a cloud of U-typed rgb declares three uchar colours but writes the packed
    uint32: 16 bytes per vertex under a header of 15."""
    header = b"ply\nformat binary_little_endian 1.0\nelement vertex 3\n"
    header += b"property float x\nproperty float y\nproperty float z\n"
    header += b"property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    body = np.zeros(3, dtype=[("xyz", "<f4", 3), ("rgb", "<u4")])
    body["xyz"], body["rgb"] = [[0, 0, 0.4], [0, 0.01, 0.4], [0.01, 0, 0.4]], 0xFF8000
    (tmp_path / "pcl.ply").write_bytes(header + body.tobytes())
    with pytest.raises(InputError, match=r"PLY body holds 48 bytes where its header declares 45 \(3 vertices of 15"):
        read_cloud(tmp_path / "pcl.ply")


def test_pcd_binary_compressed_from_open3d_reads_exactly(cloud, tmp_path):
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.points))
    pc.colors = o3d.utility.Vector3dVector(cloud.colors / 255.0)
    path = tmp_path / "c.pcd"
    assert o3d.io.write_point_cloud(str(path), pc, compressed=True)
    assert b"DATA binary_compressed\n" in path.read_bytes()[:400]
    back = read_cloud(path)
    np.testing.assert_array_equal(back.points, cloud.points.astype(np.float32))
    np.testing.assert_array_equal(back.colors, cloud.colors)


def _compressed_pcd(path, packed: int, size: int, stream: bytes, points: int = 2) -> None:
    header = f"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {points}\nHEIGHT 1\n"
    header += f"POINTS {points}\nDATA binary_compressed\n"
    path.write_bytes(header.encode() + packed.to_bytes(4, "little") + size.to_bytes(4, "little") + stream)


@pytest.mark.parametrize(
    "packed,size,stream,message",
    [
        (4, 2**31, b"\x00abc", r"inflates to 2147483648 bytes where its header declares 24 \(2 points of 12"),
        (1000, 24, b"\x00abc", "truncated PCD: 4 of the 1000 compressed bytes"),
        (4, 24, b"\x02abc", "not a valid LZF stream of its size"),  # a valid stream of 3 bytes
        (4, 24, b"\x00abc", "malformed .pcd: error in compressed data"),
    ],
)
def test_pcd_binary_compressed_sizes_are_checked_before_inflating(tmp_path, packed, size, stream, message):
    _compressed_pcd(tmp_path / "c.pcd", packed, size, stream)
    with pytest.raises(InputError, match=message):
        read_cloud(tmp_path / "c.pcd")


def test_organized_pcd_drops_its_nan_points_with_a_note(tmp_path):
    """An organized cloud (WIDTH x HEIGHT, one point per pixel) as PCL and ROS write it: NaN where
    the sensor measured nothing."""
    grid = np.stack(np.meshgrid(np.arange(4) * 0.01, np.arange(3) * 0.01), axis=-1).reshape(-1, 2)
    points = np.c_[grid, np.full(12, 0.4)].astype("<f4")
    points[[1, 5, 6, 11]] = np.nan
    header = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 4\nHEIGHT 3\n"
    header += "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 12\nDATA binary\n"
    (tmp_path / "o.pcd").write_bytes(header.encode() + points.tobytes())
    read = read_cloud_file(tmp_path / "o.pcd")
    assert read.note == "dropped 4 of 12 points with NaN coordinates (an organized cloud's invalid points)"
    np.testing.assert_array_equal(read.cloud.points, np.delete(points, [1, 5, 6, 11], axis=0))
    assert read_cloud_file(tmp_path / "o.pcd").cloud.points.shape == (8, 3)


def test_binary_pcd_with_bytes_beyond_its_points_is_refused(tmp_path):
    header = (
        b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA binary\n"
    )
    (tmp_path / "c.pcd").write_bytes(header + np.zeros((2, 4), "<f4").tobytes())
    with pytest.raises(InputError, match="PCD body holds 32 bytes where its header declares 24"):
        read_cloud(tmp_path / "c.pcd")


def test_mesh_ply_with_a_long_header_is_a_mesh(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.017)  # 2562 vertices
    data = sphere.export(file_type="ply")
    head, body = data.split(b"end_header\n", 1)
    comments = b"".join(b"comment exported with a long provenance line %04d\n" % i for i in range(120))
    path = tmp_path / "berry.ply"
    path.write_bytes(
        head.replace(b"format binary_little_endian 1.0\n", b"format binary_little_endian 1.0\n" + comments)
        + b"end_header\n"
        + body
    )
    assert path.read_bytes().index(b"element face") > 4096
    assert ply_element_counts(path) == {"vertex": 2562, "face": 5120}
    assert is_mesh(path)
    template = load_template(path)
    assert len(template.points) == 4096  # surface samples of the mesh, not its 2562 vertices


def test_what_we_write_is_read_by_trimesh(cloud, tmp_path):
    trimesh = pytest.importorskip("trimesh")
    write_ply(tmp_path / "c.ply", cloud)
    theirs = trimesh.load(tmp_path / "c.ply", process=False)
    np.testing.assert_allclose(np.asarray(theirs.vertices), cloud.points, atol=1e-8)
    np.testing.assert_array_equal(np.asarray(theirs.colors)[:, :3], cloud.colors)


@pytest.mark.parametrize("suffix", [".pts", ".xyzn", ".xyzrgb"])
def test_text_clouds_written_by_open3d_read_back(cloud, tmp_path, suffix):
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.points))
    pc.colors = o3d.utility.Vector3dVector(cloud.colors / 255.0)
    pc.normals = o3d.utility.Vector3dVector(cloud.normals)
    path = tmp_path / f"c{suffix}"
    assert o3d.io.write_point_cloud(str(path), pc)
    back = read_cloud(path)
    np.testing.assert_allclose(back.points, cloud.points, atol=1e-9)
    if suffix == ".xyzn":
        np.testing.assert_allclose(back.normals, cloud.normals, atol=1e-9)
    else:
        np.testing.assert_array_equal(back.colors, cloud.colors)


@pytest.mark.parametrize(
    "content,message",
    [
        ("x\n0 0 0.4\n", "PTS first line 'x': expected the point count"),
        ("2\n0 0 0.4\n", "PTS holds 1 points where its first line says 2"),
        ("1\n0 0 0.4 1 2\n", "PTS rows hold 5 values"),
        ("1\n0 0 0.4 0 300 0 0\n", "PTS colours must be 0 to 255"),
    ],
)
def test_malformed_pts_is_refused(tmp_path, content, message):
    (tmp_path / "c.pts").write_text(content)
    with pytest.raises(InputError, match=message):
        read_cloud(tmp_path / "c.pts")
