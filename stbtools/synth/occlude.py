"""Seeded extra occlusion of existing partial clouds: ``stbtools synth occlude INPUT OUT``.

As in the published occluded test sets, an occluder in front of the berry hides a region of the
image: the points are projected through the camera at the origin (x/z, y/z), a disc in the image
plane is centred on a random point of the cloud and grown until it covers the requested share of
points, and every point behind it is removed, whatever its depth (view-consistent). The ground
truth (``model_pcd_transformed``, ``transform_gt`` and every other array) is copied untouched.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from stbtools.batch import OutputFolder, Outcome, Sample, run_batch
from stbtools.errors import ConfigError, InputError
from stbtools.io.clouds import read_cloud, write_npz, write_ply

SUFFIXES = (".npz", ".ply")


def occluded(points: np.ndarray, coverage: float, rng: np.random.Generator) -> np.ndarray:
    """(n,) bool keep-mask: the points not behind a seeded image-plane disc covering ``coverage``.

    Parameters
    ----------
    points : (n, 3) float, metres, camera frame. If some point is not in front of the camera
        (z <= 0: some published pairs are translated copies, whose camera is elsewhere), the view
        is taken along the cloud's thinnest principal axis instead, which is the viewing direction
        of a one-view partial scan, and the projection is orthographic.
    coverage : share of the points to remove, in [0, 1).
    rng : the disc's centre is drawn from it.
    """
    n = len(points)
    if np.all(points[:, 2] > 0):
        image = points[:, :2] / points[:, 2:3]
    else:
        centred = points - points.mean(axis=0)
        axes = np.linalg.svd(centred, full_matrices=False)[2]
        image = centred @ axes[:2].T
    centre = image[rng.integers(n)]
    remove = int(round(coverage * n))
    order = np.argsort(np.linalg.norm(image - centre, axis=1), kind="stable")
    keep = np.ones(n, bool)
    keep[order[:remove]] = False
    return keep


def parse_coverages(text: str) -> tuple[float, ...]:
    """``"0.1,0.2"`` -> (0.1, 0.2); ConfigError unless each share is in [0, 1)."""
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise ConfigError(f"--coverage: expected comma-separated shares like 0.1,0.2, got {text!r}") from None
    if not values or any(not 0 <= v < 1 for v in values):
        raise ConfigError(f"--coverage: each share must be at least 0 and below 1, got {text!r}")
    return values


def input_files(path: Path) -> list[Path]:
    """The .npz and .ply files at ``path`` (a file or a folder), sorted."""
    if path.is_file():
        files = [path] if path.suffix.lower() in SUFFIXES else []
    elif path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in SUFFIXES)
    else:
        raise InputError("no such file or folder", path)
    if not files:
        raise InputError("no partial clouds (.npz pairs or .ply) to occlude", path)
    return files


def _occlude_file(src: Path, dst: Path, coverage: float, rng: np.random.Generator) -> None:
    if src.suffix.lower() == ".ply":
        cloud = read_cloud(src)
        write_ply(dst, cloud.select(occluded(cloud.points, coverage, rng)))
        return
    try:
        with np.load(src, allow_pickle=False) as archive:
            arrays = {k: archive[k] for k in archive.files}
    except (OSError, ValueError) as exc:
        raise InputError(f"malformed .npz: {exc}", src) from None
    partial = arrays.get("src_pcd")
    if partial is None or partial.ndim != 2 or partial.shape[1] != 3:
        raise InputError("not a completion pair: no (n, 3) 'src_pcd'", src)
    if len(partial) == 0 or not np.isfinite(partial).all():
        raise InputError("'src_pcd' is empty or holds NaN or infinite values", src)
    keep = occluded(partial.astype(np.float64), coverage, rng)
    # Per-point arrays of the partial (src_pcd, src_pcd_normal) lose the same points.
    for key in [k for k in arrays if k.startswith("src_pcd") and len(arrays[k]) == len(partial)]:
        arrays[key] = arrays[key][keep]
    write_npz(dst, arrays)


def occlude_files(
    input_path: str | Path,
    out: str | Path,
    coverages: Sequence[float],
    seed: int = 0,
    overwrite: bool = False,
    on_outcome: Callable[[Outcome], None] = lambda outcome: None,
) -> list[Outcome]:
    """Write ``out/coverage_<share>/<file>`` for each input file and coverage.

    The disc of each (file, coverage) is seeded from the seed, the file name and the coverage, so
    a file gives the same result alone or in a folder, and a resumed run the same bytes.
    """
    files = input_files(Path(input_path))
    output = OutputFolder(out, "synth-occlude", {"seed": seed, "coverages": list(coverages)}, overwrite,
                          inputs=(Path(input_path),))  # fmt: skip

    def process(sample: Sample) -> list[str]:
        src = sample.inputs[0]
        written = []
        for coverage in coverages:
            rng = np.random.default_rng([seed, zlib.crc32(src.name.encode()), int(round(coverage * 1e6))])
            name = f"coverage_{coverage:.2f}/{src.name}"
            _occlude_file(src, output.root / name, coverage, rng)
            written.append(name)
        return written

    return run_batch([Sample(f.name, (f,)) for f in files], process, output, on_outcome)
