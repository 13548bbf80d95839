"""Template alignment: accuracy and speed against Open3D baselines, on one core.

Real: the published test pairs (``../shared/seed-data/test``, 67), scored by CD-L1 (mm) of the posed
template against ``model_pcd_transformed``; ``--split val`` runs the validation split of ``train/``
the defaults were chosen on (real files 500..1486, every 3rd, labels whose partial lies within
3.5 mm of their ground truth). Synthetic: partials of the template seen by a simulated D435i
(``annotate.synthetic_partial``, 20-60 % of the surface visible) with known poses: centre error
(mm) and long-axis angle (degrees).

Contenders, each on the same samples in the same run:
- stbtools ``align_template`` with the default config (``depth_bias_m=0`` on synthetic data, whose
  sensor model has no subsurface bias);
- stbtools with the learned prior (``annotate align --prior learned``; real data only: its network
  learned the published labels, and on the validation split it has seen most of the berries);
- plain ICP: Open3D point-to-point ICP (30 iterations, 10 mm) from the centroid over 64 random
  orientations, best inlier RMSE (the issue's 2.08 mm baseline);
- FPFH + RANSAC + ICP: Open3D features (voxel 1.5 mm), RANSAC on feature matches, then
  point-to-plane ICP.

    .venv/bin/python bench/bench_align.py                 # real test + 60 synthetic (~1 min)
    .venv/bin/python bench/bench_align.py --split val --synthetic 0
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import single_core

single_core()

import argparse
import time

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from stbtools.align import (
    AlignConfig,
    align_template,
    estimate_view_direction,
    load_template,
)
from stbtools.annotate import align_with_prior
from stbtools.complete import CompleteConfig, make_completer
from stbtools.io.clouds import read_pair
from stbtools.metrics import chamfer_l1, nearest_distances
from stbtools.synth.partials import hanging_pose, synthetic_partial

SEED_DATA = Path(__file__).resolve().parents[2] / "shared" / "seed-data"
reg = o3d.pipelines.registration


def _pcd(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))


def plain_icp(partial: np.ndarray, template: np.ndarray, seed: int) -> np.ndarray:
    """Best-RMSE point-to-point ICP of the partial onto the template over 64 random orientations."""
    source, target = _pcd(partial), _pcd(template)
    best = None
    for rotation in Rotation.random(64, random_state=seed).as_matrix():
        start = np.eye(4)
        start[:3, :3] = rotation
        start[:3, 3] = partial.mean(0) - rotation @ template.mean(0)
        result = reg.registration_icp(
            source,
            target,
            0.01,
            np.linalg.inv(start),
            reg.TransformationEstimationPointToPoint(),
            reg.ICPConvergenceCriteria(max_iteration=30),
        )
        if best is None or result.inlier_rmse < best[0]:
            best = (result.inlier_rmse, result.transformation)
    return np.linalg.inv(best[1])


def fpfh_ransac_icp(partial: np.ndarray, template: np.ndarray, seed: int, voxel: float = 0.0015) -> np.ndarray:
    """Open3D's global registration recipe: FPFH features, RANSAC, then point-to-plane ICP."""
    o3d.utility.random.seed(seed)
    clouds = []
    # Outward normals on both (FPFH depends on their sense): the template's away from its centre,
    # the partial's towards its camera (as estimated from its shape, which also serves the copies).
    viewpoints = (template.mean(0), partial.mean(0) + 0.3 * estimate_view_direction(partial))
    for points, viewpoint, sense in zip((template, partial), viewpoints, (-1.0, 1.0)):
        cloud = _pcd(points).voxel_down_sample(voxel)
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
        cloud.orient_normals_towards_camera_location(viewpoint)
        cloud.normals = o3d.utility.Vector3dVector(sense * np.asarray(cloud.normals))
        feature = reg.compute_fpfh_feature(cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
        clouds.append((cloud, feature))
    (src, src_f), (dst, dst_f) = clouds
    coarse = reg.registration_ransac_based_on_feature_matching(
        src,
        dst,
        src_f,
        dst_f,
        True,
        1.5 * voxel,
        reg.TransformationEstimationPointToPoint(False),
        3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
        reg.RANSACConvergenceCriteria(100000, 0.999),
    )
    fine = reg.registration_icp(
        src, dst, 1.5 * voxel, coarse.transformation, reg.TransformationEstimationPointToPlane()
    )
    return fine.transformation


def _apply(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ transform[:3, :3].T + transform[:3, 3]


def real_samples(split: str) -> list[Path]:
    if split == "test":
        return sorted((SEED_DATA / "test").glob("*.npz"))
    files = [p for p in sorted((SEED_DATA / "train").glob("*.npz")) if int(p.stem.rsplit("_", 1)[1]) >= 500][::3]
    return [p for p in files if nearest_distances(read_pair(p).partial, read_pair(p).complete)[0].mean() <= 0.0035]


def timed(fn, *args):
    """``fn(*args)`` and its wall time, seconds."""
    start = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - start


def run_real(split: str, template, seed: int) -> dict:
    rows = {"stbtools": [], "stbtools, learned prior": [], "plain ICP": [], "FPFH+RANSAC+ICP": []}
    times = {k: [] for k in rows}
    views = []
    completer = make_completer(CompleteConfig("learned"))
    for path in real_samples(split):
        pair = read_pair(path)
        alignment, dt = timed(align_template, pair.partial, template, AlignConfig(), seed)
        views.append(alignment.view)
        poses = {"stbtools": (alignment.transform, dt)}
        prior, dt = timed(align_with_prior, pair.partial, template, completer)
        poses["stbtools, learned prior"] = (prior.transform, dt)
        poses["plain ICP"] = timed(plain_icp, pair.partial, template.points, seed)
        poses["FPFH+RANSAC+ICP"] = timed(fpfh_ransac_icp, pair.partial, template.points, seed)
        for name, (pose, dt) in poses.items():
            rows[name].append(1e3 * chamfer_l1(_apply(pose, template.points), pair.complete))
            times[name].append(dt)
    views = np.array(views)
    print(
        f"\nreal ({split}, {len(views)} pairs; {int((views == 'origin').sum())} seen from the origin, "
        f"{int((views != 'origin').sum())} translated copies on an estimated view)"
    )
    print(f"{'method':18s} {'CD-L1 mean mm':>14s} {'median':>7s} {'origin':>7s} {'copies':>7s} {'ms/sample':>10s}")
    for name, cds in rows.items():
        cds = np.array(cds)
        print(
            f"{name:18s} {cds.mean():14.3f} {np.median(cds):7.3f} {cds[views == 'origin'].mean():7.3f} "
            f"{cds[views != 'origin'].mean() if (views != 'origin').any() else float('nan'):7.3f} "
            f"{1e3 * np.median(times[name]):10.1f}"
        )
    return {name: (float(np.mean(c)), float(np.median(times[name]))) for name, c in rows.items()}


def run_synthetic(count: int, template, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    config = AlignConfig(depth_bias_m=0.0)
    errors = {"stbtools": [], "FPFH+RANSAC+ICP": []}
    times = {k: [] for k in errors}
    centre = template.points.mean(0)
    for k in range(count):
        pose = hanging_pose(rng)
        partial = synthetic_partial(template, pose, rng.uniform(0.2, 0.6), seed=seed * 1000 + k)
        alignment, dt = timed(align_template, partial, template, config, seed)
        found = {
            "stbtools": (alignment.transform, dt),
            "FPFH+RANSAC+ICP": timed(fpfh_ransac_icp, partial, template.points, seed),
        }
        for name, (transform, dt) in found.items():
            axis = transform[:3, 1] / np.linalg.norm(transform[:3, 1])
            errors[name].append(
                (
                    1e3 * np.linalg.norm(_apply(transform, centre) - _apply(pose, centre)),
                    np.degrees(np.arccos(np.clip(axis @ pose[:3, 1], -1, 1))),
                )
            )
            times[name].append(dt)
    print(f"\nsynthetic ({count} partials, D435i noise, 20-60 % of the surface visible)")
    print(
        f"{'method':18s} {'centre median mm':>17s} {'p90':>6s} {'axis <= 5 deg':>14s} {'axis median':>12s} {'ms/sample':>10s}"
    )
    out = {}
    for name, e in errors.items():
        e = np.array(e)
        share = float(np.mean(e[:, 1] <= 5))
        print(
            f"{name:18s} {np.median(e[:, 0]):17.2f} {np.percentile(e[:, 0], 90):6.2f} {100 * share:13.1f}% "
            f"{np.median(e[:, 1]):12.1f} {1e3 * np.median(times[name]):10.1f}"
        )
        out[name] = (float(np.median(e[:, 0])), share, float(np.median(times[name])))
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--split", choices=("test", "val", "none"), default="test")
    parser.add_argument("--synthetic", type=int, default=60, help="synthetic samples (0: none)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    template = load_template(SEED_DATA / "template" / "strawberry_fruit.xyz")
    verdicts = []
    if args.split != "none":
        real = run_real(args.split, template, args.seed)
        ours, icp, fpfh = real["stbtools"], real["plain ICP"], real["FPFH+RANSAC+ICP"]
        print(
            f"ratio CD-L1 stbtools / plain ICP {ours[0] / icp[0]:.2f}, / FPFH+RANSAC+ICP {ours[0] / fpfh[0]:.2f}; "
            f"time FPFH+RANSAC+ICP / stbtools {fpfh[1] / ours[1]:.2f}x, plain ICP / stbtools {icp[1] / ours[1]:.2f}x"
        )
        if args.split == "test":
            verdicts.append(("real mean CD-L1 <= 1.2 mm", ours[0] <= 1.2))
        verdicts.append(
            ("real: <= 100 ms per sample, as accurate as FPFH+RANSAC+ICP", ours[1] <= 0.1 and ours[0] <= fpfh[0])
        )
    if args.synthetic:
        synth = run_synthetic(args.synthetic, template, args.seed)
        ours, fpfh = synth["stbtools"], synth["FPFH+RANSAC+ICP"]
        print(f"time FPFH+RANSAC+ICP / stbtools {fpfh[2] / ours[2]:.2f}x")
        verdicts.append(("synthetic centre error median <= 1 mm", ours[0] <= 1.0))
        verdicts.append(("synthetic axis within 5 deg for >= 95 %", ours[1] >= 0.95))
    print()
    for name, ok in verdicts:
        print(f"{'PASS' if ok else 'FAIL'}  {name}")
    return 0 if all(ok for _, ok in verdicts) else 1


if __name__ == "__main__":
    sys.exit(main())
