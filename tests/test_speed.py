"""Per-sample overheads cut for the whole-command speed (bench/bench_commands.py), pinned: a file
that every sample reads is hashed once per batch, logs of earlier releases still resume, and the
imports a command does not use stay out of it."""

from __future__ import annotations

import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.distance import cdist
from typer.testing import CliRunner

import stbtools.batch
import stbtools.io.images
from stbtools.annotate import check_pair
from stbtools.batch import OutputFolder, Sample, hash_inputs, run_batch
from stbtools.cli.main import app
from stbtools.errors import InputError
from stbtools.geometry import farthest_point_sample
from stbtools.io.clouds import read_pair
from stbtools.metrics import chamfer_l1, chamfer_l2, fscore, nearest_distances, score_completion

ROOT = Path(__file__).resolve().parents[1]


def _samples(tmp_path: Path, count: int) -> tuple[list[Sample], Path]:
    shared = tmp_path / "in" / "coco.json"
    shared.parent.mkdir()
    shared.write_text('{"every": "frame"}')
    samples = []
    for k in range(count):
        own = tmp_path / "in" / f"{k}.txt"
        own.write_text(f"frame {k}")
        samples.append(Sample(f"s{k}", (own, shared)))
    return samples, shared


def _process(root: Path, calls: list[str]):
    def process(sample: Sample) -> list[str]:
        calls.append(sample.id)
        (root / f"{sample.id}.out").write_text(sample.inputs[0].read_text())
        return [f"{sample.id}.out"]

    return process


def test_a_file_every_sample_reads_is_hashed_once_per_batch(tmp_path, monkeypatch):
    samples, shared = _samples(tmp_path, 5)
    read = []
    digest = stbtools.batch._file_digest
    monkeypatch.setattr(stbtools.batch, "_file_digest", lambda path: read.append(path) or digest(path))
    out = OutputFolder(tmp_path / "out", "test", {})
    outcomes = run_batch(samples, _process(out.root, []), out)
    assert [o.status for o in outcomes] == ["done"] * 5
    assert read.count(shared) == 1
    assert sorted(read) == sorted({shared, *(s.inputs[0] for s in samples)})


def test_the_inputs_hash_covers_names_and_bytes_in_order(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    a.write_bytes(b"12")
    b.write_bytes(b"3")
    base = hash_inputs([a, b])
    assert hash_inputs([a, b], {}) == base
    assert hash_inputs([b, a]) != base
    b.write_bytes(b"4")
    assert hash_inputs([a, b]) != base
    c = tmp_path / "c"
    c.write_bytes(b"4")
    assert hash_inputs([a, c]) != hash_inputs([a, b])  # the name counts
    with pytest.raises(InputError, match="no such file"):
        hash_inputs([tmp_path / "missing"])


@pytest.mark.parametrize(
    ("module", "absent"),
    [
        ("stbtools.cli.segment", ("scipy", "torch", "open3d")),
        ("stbtools.cli.complete", ("scipy", "torch", "open3d")),
        ("stbtools.cli.denoise", ("scipy", "torch", "open3d")),
        ("stbtools.complete.learned", ("scipy", "open3d")),
    ],
)
def test_commands_import_only_what_they_use(module, absent):
    """segment (masks, the default filter) and complete (learned) run without scipy's slow
    imports; torch loads only when the learned method is built."""
    code = f"import sys, {module}; print(sorted({{m.split('.')[0] for m in sys.modules}} & {set(absent)!r}))"
    loaded = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert loaded.stdout.strip() == "[]"


# Frees and allocates again, ten times, what a frame's arrays hold at once (five of 10 MB); prints
# the page faults that took, before and after keep_freed_memory.
_FAULTS = """
import resource, sys
import numpy as np
from stbtools.batch import keep_freed_memory

def faults():
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(10):
        arrays = [np.ones(10 << 20, np.uint8) for _ in range(5)]
        del arrays
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before

print(faults(), keep_freed_memory(), faults())
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_memory_is_reused_by_the_next_sample(tmp_path, monkeypatch):
    """A batch keeps the memory a sample frees for the next one: without it glibc gave every
    frame's arrays back and faulted them in again (10 to 20 ms of system time per frame)."""
    done = subprocess.run([sys.executable, "-c", _FAULTS], cwd=ROOT, capture_output=True, text=True, check=True)
    before, was_set, after = done.stdout.split()
    assert was_set == "True"
    # glibc's own adaptive thresholds keep some (21,000 faults measured, of 128,000 pages
    # allocated); with the setting only the first round's pages fault (2,000).
    assert int(after) < int(before) / 5
    # The command sets it for its process (and the workers it forks), not the library.
    calls = []
    monkeypatch.setattr(stbtools.batch, "keep_freed_memory", lambda: calls.append(1))
    samples, _ = _samples(tmp_path, 2)
    out = OutputFolder(tmp_path / "out", "test", {})
    run_batch(samples, _process(out.root, []), out)
    assert calls == []
    assert CliRunner().invoke(app, ["report", str(tmp_path / "nothing"), str(tmp_path / "rep")]).exit_code == 2
    assert calls == [1]


# Runs ``python -m stbtools ARGS`` and prints, as it exits, whether torch was imported.
_TORCH_PROBE = (
    "import atexit, runpy, sys; sys.argv = ['stbtools', *sys.argv[1:]]; "
    "atexit.register(lambda: print('torch' in sys.modules, file=sys.stderr)); "
    "runpy.run_module('stbtools', run_name='__main__')"
)


@pytest.mark.parametrize(("method", "loads_torch"), [("ellipsoid", False), ("learned", True)])
def test_torch_loads_for_the_learned_completion_only(tmp_path, method, loads_torch):
    """The whole command, not only its module: completing with a geometric method never imports
    torch (over a second of every start-up); the learned method does, which shows the probe sees it."""
    from stbtools.io.clouds import write_ply
    from stbtools.types import Cloud

    rng = np.random.default_rng(0)
    normal = rng.normal(size=(600, 3))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    normal[:, 2] = -np.abs(normal[:, 2])  # the half facing the camera
    (tmp_path / "in").mkdir()
    write_ply(tmp_path / "in" / "berry.ply", Cloud(normal * [0.014, 0.014, 0.018] + [0.0, 0.0, 0.35]))
    done = subprocess.run(
        [sys.executable, "-c", _TORCH_PROBE, "complete", tmp_path / "in", tmp_path / "out", "--method", method],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert (tmp_path / "out" / "berry.ply").is_file()
    assert done.stderr.strip().splitlines()[-1] == str(loads_torch)


def _clouds(seed: int, n: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    gt = rng.normal(size=(m, 3)) * 0.012 + [0.0, 0.0, 0.4]
    pred = gt[rng.integers(0, m, n)] + rng.normal(size=(n, 3)) * 0.001
    return pred, gt


@pytest.mark.parametrize(("n", "m"), [(893, 893), (1024, 893), (4096, 893), (300, 893), (3000, 3000)])
def test_scores_reusing_the_ground_truths_tree_are_the_same_numbers(n, m):
    """score_completion builds the ground truth's tree once (also for the farthest-point sampled
    prediction) and queries small clouds in input order: the same numbers, to the bit, as the
    separate metrics."""
    pred, gt = _clouds(n, n, m)
    scores = score_completion(pred, gt)
    assert scores.cd_l1_mm == 1e3 * chamfer_l1(pred, gt)
    assert scores.cd_l2_mm2 == 1e6 * chamfer_l2(pred, gt)
    assert scores.fscore_at(2.0) == fscore(pred, gt, 0.002)
    expected = chamfer_l1(farthest_point_sample(pred, m), gt) if n > m else chamfer_l1(pred, gt)
    assert scores.cd_l1_fps_mm == 1e3 * expected
    d = cdist(pred, gt)
    da, db = nearest_distances(pred, gt)
    assert (da == d.min(axis=1)).all() and (db == d.min(axis=0)).all()


def test_label_review_distances_are_those_of_nearest_distances(seed_data):
    """check_pair takes the partial's distances from the ground truth's own tree (the one its
    alignment uses), not from a second pair of trees: the same, exact numbers."""
    for path in sorted((seed_data / "test").glob("*.npz"))[:8]:
        pair = read_pair(path)
        record = check_pair(pair)
        d = nearest_distances(pair.partial, pair.complete)[0]
        assert record["partial_to_gt_mean_m"] == float(d.mean())
        assert record["partial_to_gt_p90_m"] == float(np.percentile(d, 90))
        assert record["near_fraction"] == float(np.mean(d <= 0.005))


def _via_bgr(path: Path) -> np.ndarray:
    """What read_image(color=True) gave before 8-bit RGB PNGs decoded straight to RGB."""
    import cv2

    image = cv2.imdecode(np.fromfile(path, np.uint8), cv2.IMREAD_UNCHANGED)
    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    elif image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def test_colour_images_decode_to_the_same_pixels(tmp_path):
    """8-bit RGB PNGs decode straight to RGB: the same pixels as decoding to BGR and swapping,
    for PNGs of OpenCV (stbtools' own frames) and of Pillow (adaptive filters, a transparent
    colour); other kinds take the old way."""
    import cv2

    from stbtools.io.images import read_image, write_png

    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    rgb[:10] = rgb[0, 0]  # flat rows, for filters other than Sub
    names = ["stbtools.png", "default.png", "rgba.png", "grey.png", "photo.jpg"]
    write_png(tmp_path / "stbtools.png", rgb)
    cv2.imwrite(str(tmp_path / "default.png"), rgb[:, :, ::-1])
    cv2.imwrite(str(tmp_path / "rgba.png"), np.dstack([rgb[:, :, ::-1], rgb[:, :, 0]]))
    cv2.imwrite(str(tmp_path / "grey.png"), rgb[:, :, 0])
    cv2.imwrite(str(tmp_path / "photo.jpg"), rgb[:, :, ::-1])
    try:
        from PIL import Image
    except ImportError:
        pass
    else:
        Image.fromarray(rgb).save(tmp_path / "pillow.png", optimize=True)
        Image.fromarray(rgb).save(tmp_path / "transparent.png", transparency=tuple(int(v) for v in rgb[0, 0]))
        Image.fromarray(rgb[:, :, 0]).convert("P").save(tmp_path / "palette.png")
        names += ["pillow.png", "transparent.png", "palette.png"]
    for name in names:
        got = read_image(tmp_path / name, color=True)
        assert got.dtype == np.uint8 and got.shape == (37, 53, 3) and got.flags.c_contiguous, name
        assert np.array_equal(got, _via_bgr(tmp_path / name)), name
    assert np.array_equal(read_image(tmp_path / "stbtools.png", color=True), rgb)
    cv2.imwrite(str(tmp_path / "deep.png"), rgb.astype(np.uint16) * 257)
    with pytest.raises(InputError, match="must be 8-bit"):
        read_image(tmp_path / "deep.png", color=True)


def _png(pixels: np.ndarray, filters: list[int], chunks: int = 3, tail: bytes = b"") -> bytes:
    """A PNG of 8-bit RGB (h, w, 3) or 16-bit grey (h, w) ``pixels``, row y filtered with
    ``filters[y]`` (0 None, 1 Sub, 2 Up, 3 Average), its zlib stream (plus ``tail``) split over
    ``chunks`` IDAT chunks."""
    grey = pixels.ndim == 2
    rows = (pixels.astype(">u2").view(np.uint8) if grey else pixels).reshape(len(pixels), -1).astype(np.int64)
    bpp = 2 if grey else 3
    above = np.zeros_like(rows[0])
    lines = []
    for row, kind in zip(rows, filters):
        left = np.concatenate([np.zeros(bpp, np.int64), row[:-bpp]])
        predictor = {0: 0, 1: left, 2: above, 3: (left + above) // 2}[kind]
        lines.append(bytes([kind]) + ((row - predictor) % 256).astype(np.uint8).tobytes())
        above = row
    stream = zlib.compress(b"".join(lines)) + tail
    cut = np.linspace(0, len(stream), chunks + 1).astype(int)

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    h, w = pixels.shape[:2]
    header = chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 16 if grey else 8, 0 if grey else 2, 0, 0, 0))
    return (
        b"\x89PNG\r\n\x1a\n"
        + header
        + b"".join(chunk(b"IDAT", stream[a:b]) for a, b in zip(cut[:-1], cut[1:]))
        + chunk(b"IEND", b"")
    )


@pytest.fixture(params=["zlib", "none"])
def inflater(request, monkeypatch):
    """The PNG fast path with zlib standing in for isal (the same stream format), or without an
    inflater (isal not installed: OpenCV decodes every PNG)."""

    calls: list[int] = []

    def decompressobj():
        calls.append(1)
        return zlib.decompressobj()

    monkeypatch.setattr(stbtools.io.images, "_inflater", lambda: decompressobj if request.param == "zlib" else None)
    return request.param, calls


def test_pngs_decode_to_the_pixels_opencv_gives(tmp_path, inflater):
    """With an inflater, PNGs as stbtools writes them (8-bit RGB, 16-bit grey; rows filtered with
    None, Sub or Up) are decoded by numpy, to OpenCV's very pixels; a row with another filter, or
    a stream with bytes after its end, goes to OpenCV; damage is refused as before."""
    import cv2

    from stbtools.io.images import read_image, write_png
    from stbtools.io.masks import write_id_masks

    kind, calls = inflater
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (23, 31, 3), dtype=np.uint8)
    depth = rng.integers(0, 65536, (23, 31), dtype=np.uint16)
    files = {}
    write_png(tmp_path / "rgb.png", rgb)
    write_png(tmp_path / "depth.png", depth)
    write_id_masks(tmp_path, "ids", (depth % 3).astype(np.uint16), {1: "ripe", 2: "unripe"})
    files.update({"rgb.png": True, "depth.png": False, "ids.png": False})
    mixed = [0, 1, 2] * 7 + [2, 1]
    for name, pixels, filters in (
        ("mixed-rgb.png", rgb, mixed),
        ("mixed-depth.png", depth, mixed),
        ("up-first.png", rgb, [2] * 23),
        ("average.png", rgb, [1] * 11 + [3] + [1] * 11),
    ):
        (tmp_path / name).write_bytes(_png(pixels, filters))
        files[name] = pixels.ndim == 3
    (tmp_path / "tail.png").write_bytes(_png(depth, [1] * 23, tail=b"\0\0"))
    files["tail.png"] = False
    for name, colour in files.items():
        path = tmp_path / name
        expected = _via_bgr(path) if colour else cv2.imdecode(np.fromfile(path, np.uint8), cv2.IMREAD_UNCHANGED)
        got = read_image(path, color=colour)
        assert got.dtype == expected.dtype and got.flags.c_contiguous, name
        assert np.array_equal(got, expected), name
    assert np.array_equal(read_image(tmp_path / "rgb.png", color=True), rgb)
    assert np.array_equal(read_image(tmp_path / "mixed-depth.png", color=False), depth)
    assert len(calls) == (len(files) + 2 if kind == "zlib" else 0)  # every PNG here was tried
    # A stream cut short (its chunks and CRCs intact) is refused, as OpenCV refuses it.
    whole = _png(rgb, [1] * 23, chunks=1)
    start = whole.index(b"IDAT") + 4
    length = int.from_bytes(whole[start - 8 : start - 4], "big")
    body = whole[start : start + length][:-40]
    cut = (
        whole[: start - 8]
        + len(body).to_bytes(4, "big")
        + b"IDAT"
        + body
        + zlib.crc32(b"IDAT" + body).to_bytes(4, "big")
        + whole[start + length + 4 :]
    )
    (tmp_path / "cut.png").write_bytes(cut)
    with pytest.raises(InputError):
        read_image(tmp_path / "cut.png", color=True)
