"""Speed benchmark of the denoise + segment stages against the usual Open3D chain.

Run by hand, never in CI:

    .venv/bin/python bench/bench_denoise_segment.py [--repeats 30] [--baseline-repeats 5] [--seed 0]

One synthetic 1280x720 frame with five berries (``berry_scene``); the detections are the
ground-truth masks, one ``Instance`` per berry, as a detector would give them. Two chains turn the
frame into per-berry point clouds:

- **stbtools**: ``denoise_frame`` then ``extract_instances`` (the whole per-frame work);
- **baseline**, the same published steps done the usual way with Open3D on the whole scene cloud:
  5x5 median blur (OpenCV), ``RGBDImage.create_from_color_and_depth`` +
  ``PointCloud.create_from_rgbd_image``, the voxel density filter through
  ``voxel_down_sample_and_trace`` (drop points in 0.05 m voxels holding fewer than 30 points),
  ``remove_statistical_outlier(20, 2.0)`` on the scene, then per berry the points under its mask
  and the MAD filter (distance to centroid <= median + 3 MAD).

Everything runs on one core. ``OMP_NUM_THREADS=1`` is NOT enough for Open3D 0.20: its wheel is built
with TBB, not OpenMP (``libOpen3D.so`` links ``libtbb.so.12`` and no ``libgomp``), and TBB ignores
the OpenMP variables; measured here (2 cores), ``remove_statistical_outlier`` and
``estimate_normals`` alone still used ~1.8-1.9 cores with OMP_NUM_THREADS=1, and the whole Open3D
chain ~1.5 (``--no-pin``). TBB does respect the process's CPU affinity,
so this script pins itself to one CPU (``os.sched_setaffinity``) before importing numpy, OpenCV or
Open3D; the table's "cores" column (process CPU time / wall time) shows that it worked (1.00).
``--no-pin`` turns the pinning off, to see what Open3D does with all cores.

The targets (from the issue): stbtools at least 20x faster than the Open3D chain, and under 30 ms
per frame on one core. The exit status is 1 if the chains disagree or a target is missed.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import Timing, single_core


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=30, help="timed runs of the stbtools chain (default 30)")
    p.add_argument("--baseline-repeats", type=int, default=5, help="timed runs of the Open3D chain (default 5)")
    p.add_argument(
        "--warmup",
        type=int,
        default=3,
        help="untimed runs of the stbtools chain first (default 3; the baseline gets 1)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the synthetic scene (default 0)")
    p.add_argument(
        "--no-pin", action="store_true", help="do not pin the process to one CPU (Open3D then uses every core)"
    )
    return p.parse_args()


ARGS = parse_args() if __name__ == "__main__" else None
if ARGS is not None:
    single_core(pin=not ARGS.no_pin)  # before numpy, OpenCV and Open3D are imported

import time
from dataclasses import dataclass, replace

import cv2
import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from stbtools.denoise import DenoiseConfig, denoise_depth, denoise_frame
from stbtools.segment import SegmentConfig, extract_instances
from stbtools.synth.ellipsoids import D435I_COLOUR_1280, berry_scene
from stbtools.types import Ellipsoid, Frame, Instance

cv2.setNumThreads(1)
o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)  # (0.20 has no "set_verbose_level")

TARGET_RATIO = 20.0
TARGET_MS = 30.0
# Agreement demanded of the per-berry point sets of the two chains.
MAX_COUNT_DIFF = 0.15
MIN_MATCHED = 0.95
MATCH_M = 0.001

# stbtools' extra mask filters, which the published chain does not have, turned off (only those
# SegmentConfig has: the bench keeps working if one is renamed or removed).
_EXTRA_FILTERS_OFF = {"mask_erosion_px": 0, "depth_edge_m": 0.0}
LIKE_FOR_LIKE = replace(SegmentConfig(), **{k: v for k, v in _EXTRA_FILTERS_OFF.items() if hasattr(SegmentConfig(), k)})


def describe(config: SegmentConfig) -> str:
    return ", ".join(f"{k}={getattr(config, k)}" for k in _EXTRA_FILTERS_OFF if hasattr(config, k))


# --------------------------------------------------------------------------- baseline: Open3D


def baseline_chain(frame: Frame, detections: list[Instance], times: dict[str, float] | None = None) -> list[np.ndarray]:
    """The published steps done the usual way with Open3D; (n, 3) points per detection.

    ``times``, if given, receives the seconds spent in each step.
    """
    dn, cam = DenoiseConfig(), frame.camera
    t0 = time.perf_counter()
    depth = cv2.medianBlur(frame.depth, dn.median_kernel_px)
    rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(frame.rgb),
        o3d.geometry.Image(depth),
        depth_scale=cam.depth_scale,
        depth_trunc=dn.max_range_m,
        convert_rgb_to_intensity=False,  # the default (True) would turn the colours to grey
    )
    intrinsic = o3d.camera.PinholeCameraIntrinsic(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
    pcd = o3d.geometry.PointCloud.create_from_rgbd_image(rgbd, intrinsic)
    # create_from_rgbd_image emits the pixels with depth > 0 in row-major order (verified by
    # check_pixel_order): this is each point's pixel, which the masks need later on.
    pixel = np.flatnonzero(np.asarray(rgbd.depth).ravel() > 0)
    t1 = time.perf_counter()

    # Voxel density filter keeping the correspondence to pixels: trace which points fall in each
    # voxel, keep those of voxels holding at least 30. The trace grid is anchored at min_bound, as
    # stbtools anchors its grid at the cloud's minimum corner.
    _, _, members = pcd.voxel_down_sample_and_trace(dn.voxel_size_m, pcd.get_min_bound(), pcd.get_max_bound(), False)
    dense = [np.asarray(m) for m in members if len(m) >= dn.min_points_per_voxel]
    kept = np.sort(np.concatenate(dense)) if dense else np.zeros(0, np.int64)
    # The kept points as a new cloud: rebuilding it from numpy is the fastest way measured here
    # (~40 ms; pcd.select_by_index(kept) spends ~140 ms converting the index array).
    filtered = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(pcd.points)[kept]))
    filtered.colors = o3d.utility.Vector3dVector(np.asarray(pcd.colors)[kept])
    pcd = filtered
    pixel = pixel[kept]
    t2 = time.perf_counter()

    pcd, inliers = pcd.remove_statistical_outlier(nb_neighbors=20, std_ratio=2.0)
    pixel = pixel[np.asarray(inliers, dtype=np.int64)]
    points = np.asarray(pcd.points)
    t3 = time.perf_counter()

    clouds = []
    for det in detections:
        berry = points[det.mask.ravel()[pixel]]
        if len(berry) >= 3:
            dist = np.linalg.norm(berry - berry.mean(axis=0), axis=1)
            median = np.median(dist)
            berry = berry[dist <= median + 3.0 * np.median(np.abs(dist - median))]
        clouds.append(berry)
    t4 = time.perf_counter()
    if times is not None:
        for name, seconds in (
            ("o3d: median + rgbd + cloud", t1 - t0),
            ("o3d: voxel density filter", t2 - t1),
            ("o3d: statistical outliers", t3 - t2),
            ("o3d: masks + MAD", t4 - t3),
        ):
            times[name] = times.get(name, 0.0) + seconds
    return clouds


def check_pixel_order(frame: Frame) -> None:
    """create_from_rgbd_image must give the valid pixels in row-major order, or the baseline's
    mask selection would be wrong: compare its points and colours with our own back-projection."""
    cam = frame.camera
    depth = cv2.medianBlur(frame.depth, 5)
    rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(frame.rgb),
        o3d.geometry.Image(depth),
        depth_scale=cam.depth_scale,
        depth_trunc=2.0,
        convert_rgb_to_intensity=False,
    )
    pcd = o3d.geometry.PointCloud.create_from_rgbd_image(
        rgbd, o3d.camera.PinholeCameraIntrinsic(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
    )
    z_img = np.asarray(rgbd.depth).ravel()
    pixel = np.flatnonzero(z_img > 0)
    v, u = np.divmod(pixel, cam.width)
    z = z_img[pixel].astype(np.float64)
    expected = np.stack([(u - cam.cx) * z / cam.fx, (v - cam.cy) * z / cam.fy, z], axis=1)
    points, colours = np.asarray(pcd.points), np.asarray(pcd.colors)
    if points.shape != expected.shape:
        raise AssertionError(f"Open3D made {len(points)} points from {len(pixel)} valid pixels")
    err = np.abs(points - expected).max()
    colour_err = np.abs(colours * 255.0 - frame.rgb.reshape(-1, 3)[pixel]).max()
    if err > 1e-9 or colour_err > 1e-6:
        raise AssertionError(
            f"create_from_rgbd_image is not in row-major pixel order (max error {err} m, colour {colour_err})"
        )
    print(
        f"pixel order: create_from_rgbd_image gives the {len(pixel)} valid pixels in row-major order "
        f"(max point error {err:.1e} m, colour error {colour_err:.1e})"
    )


def check_voxel_filters(frame: Frame) -> None:
    """Compare the pixels kept by our voxel density filter with those kept by Open3D's trace."""
    ours = denoise_depth(frame.depth, frame.camera).ravel() > 0
    cam, dn = frame.camera, DenoiseConfig()
    depth = cv2.medianBlur(frame.depth, 5)
    rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(frame.rgb),
        o3d.geometry.Image(depth),
        depth_scale=cam.depth_scale,
        depth_trunc=dn.max_range_m,
        convert_rgb_to_intensity=False,
    )
    pcd = o3d.geometry.PointCloud.create_from_rgbd_image(
        rgbd, o3d.camera.PinholeCameraIntrinsic(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
    )
    pixel = np.flatnonzero(np.asarray(rgbd.depth).ravel() > 0)
    _, _, members = pcd.voxel_down_sample_and_trace(dn.voxel_size_m, pcd.get_min_bound(), pcd.get_max_bound(), False)
    theirs = np.zeros_like(ours)
    for m in members:
        if len(m) >= dn.min_points_per_voxel:
            theirs[pixel[np.asarray(m)]] = True
    print(
        f"voxel filter: {len(pixel)} valid pixels, {len(members)} occupied voxels; kept {ours.sum()} (stbtools) "
        f"vs {theirs.sum()} (Open3D trace), {np.count_nonzero(ours != theirs)} pixels differ"
    )


# --------------------------------------------------------------------------- agreement


@dataclass
class Agreement:
    id: int
    ours: int
    theirs: int
    mean_nn_mm: float  # symmetric mean nearest-neighbour distance
    ours_matched: float  # fraction of our points within MATCH_M of a baseline point
    theirs_matched: float  # and the other way round
    identical: (
        float  # fraction of our points within 1 um of a baseline point: the same pixel (neighbours are >= 0.3 mm apart)
    )
    ours_rms_mm: float  # RMS distance of our points to the true berry surface
    theirs_rms_mm: float  # and of the baseline's

    @property
    def count_diff(self) -> float:
        return self.ours / self.theirs - 1.0

    def ok(self, both_ways: bool) -> bool:
        """Counts within MAX_COUNT_DIFF and MIN_MATCHED of our points matched; ``both_ways`` also
        demands it of the baseline's points (only fair when stbtools' extra mask filters are off)."""
        matched = min(self.ours_matched, self.theirs_matched) if both_ways else self.ours_matched
        return abs(self.count_diff) <= MAX_COUNT_DIFF and matched >= MIN_MATCHED


def compare(k: int, ours: np.ndarray, theirs: np.ndarray, truth: Ellipsoid) -> Agreement:
    if len(ours) == 0 or len(theirs) == 0:
        return Agreement(k, len(ours), max(len(theirs), 1), float("inf"), 0.0, 0.0, 0.0, float("inf"), float("inf"))
    d_ours = cKDTree(theirs).query(ours)[0]
    d_theirs = cKDTree(ours).query(theirs)[0]
    rms = lambda points: 1000.0 * float(np.sqrt(np.mean(truth.surface_distance(points) ** 2)))  # noqa: E731
    return Agreement(
        k,
        len(ours),
        len(theirs),
        500.0 * (d_ours.mean() + d_theirs.mean()),
        float(np.mean(d_ours <= MATCH_M)),
        float(np.mean(d_theirs <= MATCH_M)),
        float(np.mean(d_ours <= 1e-6)),
        rms(ours),
        rms(theirs),
    )


def print_agreement(title: str, rows: list[Agreement], both_ways: bool) -> None:
    print(f"\n{title}")
    print(
        f"  {'berry':>5} {'stbtools':>9} {'Open3D':>7} {'count':>7} {'mean NN':>8} {'ours<=1mm':>10} {'o3d<=1mm':>9} "
        f"{'same px':>8} {'truth RMS ours/o3d':>19}  ok"
    )
    for a in rows:
        print(
            f"  {a.id:>5} {a.ours:>9} {a.theirs:>7} {a.count_diff:>+7.1%} {a.mean_nn_mm:>6.3f}mm "
            f"{a.ours_matched:>10.1%} {a.theirs_matched:>9.1%} {a.identical:>8.1%} "
            f"{a.ours_rms_mm:>9.2f} /{a.theirs_rms_mm:>5.2f}mm  {'yes' if a.ok(both_ways) else 'NO'}"
        )


# --------------------------------------------------------------------------- timing


def clock() -> tuple[float, float]:
    return time.perf_counter(), time.process_time()


def time_stbtools(frame: Frame, detections: list[Instance], seg_config: SegmentConfig, repeats: int, warmup: int):
    dn = DenoiseConfig()
    for _ in range(warmup):
        extract_instances(denoise_frame(frame, dn), detections, seg_config)
    total, denoise, segment = Timing(), Timing(), Timing()
    for _ in range(repeats):
        w0, c0 = clock()
        scene = denoise_frame(frame, dn)
        w1, c1 = clock()
        extract_instances(scene, detections, seg_config)
        w2, c2 = clock()
        denoise.add(w1 - w0, c1 - c0)
        segment.add(w2 - w1, c2 - c1)
        total.add(w2 - w0, c2 - c0)
    return total, denoise, segment


def time_baseline(frame: Frame, detections: list[Instance], repeats: int) -> tuple[Timing, dict[str, float]]:
    baseline_chain(frame, detections)  # warm-up
    total, parts = Timing(), {}
    for _ in range(repeats):
        w0, c0 = clock()
        baseline_chain(frame, detections, parts)
        w1, c1 = clock()
        total.add(w1 - w0, c1 - c0)
    return total, {name: 1000.0 * seconds / repeats for name, seconds in parts.items()}


# --------------------------------------------------------------------------- main


def main(args: argparse.Namespace) -> int:
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    print(
        f"stbtools denoise + segment benchmark: seed {args.seed}, {args.repeats} runs (stbtools), "
        f"{args.baseline_repeats} runs (Open3D {o3d.__version__}); CPUs allowed {cpus} of {os.cpu_count()}"
        f"{' (pinned)' if not args.no_pin else ' (NOT pinned)'}"
    )
    synthetic = berry_scene(args.seed, D435I_COLOUR_1280, berries=5)
    frame = synthetic.frame
    detections = [Instance(k, b.kind, 1.0, synthetic.instance_ids == k) for k, b in enumerate(synthetic.berries, 1)]
    print(
        f"frame {frame.camera.width}x{frame.camera.height}, {len(detections)} berries, "
        f"mask pixels {[int(d.mask.sum()) for d in detections]}"
    )
    check_pixel_order(frame)
    check_voxel_filters(frame)

    # ---- agreement of the results, per berry
    # Systematic differences between the chains (both start from the same median-filtered depth,
    # so matching points are the very same pixels: see the "same px" column):
    # - stbtools erodes each mask by 1 pixel (SegmentConfig.mask_erosion_px=1), the baseline does
    #   not: the rim ring of each mask (about 2 pi r pixels, ~5 % of a berry) is missing from ours;
    # - stbtools drops mask pixels on depth edges (SegmentConfig.depth_edge_m, 3x3 depth span above
    #   1 cm), the baseline does not: the berry's rim against the wall and where a leaf covers it;
    # - the baseline's statistical outlier removal on the whole scene removes points at depth
    #   edges too (about 1 % of a berry's mask here), which stbtools with these filters off keeps;
    # - the MAD filter's threshold depends on the set it sees, so the above moves it a little;
    # - the voxel density filters agree nearly to the pixel (float32 voxel keys in stbtools,
    #   float64 in Open3D, differ at voxel boundaries; see the "voxel filter" line above).
    # "like for like" turns stbtools' extra mask filters off; the default keeps them.
    # Checks: like for like, counts within 15 % and >= 95 % of the points of each chain within 1 mm
    # of the other's. With stbtools' defaults its filters remove more (the rims), by design: then
    # the counts must still be within 15 % and >= 95 % of our points be baseline points, but the
    # baseline's rim points have no partner in ours (printed, not demanded); the "truth RMS"
    # column (distance to the true ellipsoid) says whether what the filters removed was bad.
    baseline = baseline_chain(frame, detections)
    problems = []
    for name, seg_config, both_ways in (
        ("like for like", LIKE_FOR_LIKE, True),
        ("stbtools default", SegmentConfig(), False),
    ):
        seg = extract_instances(denoise_frame(frame), detections, seg_config)
        ours = {inst.id: inst.cloud.points for inst in seg.instances}
        rows = [
            compare(d.id, ours.get(d.id, np.zeros((0, 3))), base, truth)
            for d, base, truth in zip(detections, baseline, synthetic.berries)
        ]
        print_agreement(f"agreement per berry, {name} ({describe(seg_config)}) vs Open3D chain:", rows, both_ways)
        bad = [a.id for a in rows if not a.ok(both_ways)]
        if bad:
            problems.append(
                f"{name}: berries {bad} disagree (count within {MAX_COUNT_DIFF:.0%}, >= {MIN_MATCHED:.0%} "
                f"of points within {MATCH_M * 1000:.0f} mm{' both ways' if both_ways else ''})"
            )

    # ---- timing
    print("\ntiming ...", flush=True)
    ours_total, ours_denoise, ours_segment = time_stbtools(
        frame, detections, SegmentConfig(), args.repeats, args.warmup
    )
    ours0_total, _, _ = time_stbtools(frame, detections, LIKE_FOR_LIKE, args.repeats, 1)
    base_total, base_parts = time_baseline(frame, detections, args.baseline_repeats)

    ratio = base_total.median / ours_total.median
    print(f"\n{'ms per frame (wall)':<38} {'median':>9} {'min':>9} {'cpu med':>9} {'cores':>6}")
    for name, t in (
        ("stbtools (denoise + segment)", ours_total),
        ("  denoise_frame", ours_denoise),
        ("  extract_instances (5 berries)", ours_segment),
        ("stbtools, like for like", ours0_total),
        ("Open3D chain", base_total),
    ):
        print(f"{name:<38} {1000 * t.median:>9.2f} {1000 * t.best:>9.2f} {1000 * t.cpu_median:>9.2f} {t.cores:>6.2f}")
    for name, ms in base_parts.items():
        print(f"  {name:<36} {ms:>9.2f} {'(mean)':>9}")
    print(
        f"ratio Open3D / stbtools (medians)      {ratio:>9.1f}x   (min / min {base_total.best / ours_total.best:.1f}x)"
    )

    print("\ntargets")
    ratio_ok = ratio >= TARGET_RATIO
    ms_ok = 1000 * ours_total.median < TARGET_MS
    print(
        f"  at least {TARGET_RATIO:.0f}x faster than the Open3D chain: {ratio:.1f}x  {'PASS' if ratio_ok else 'FAIL'}"
    )
    print(
        f"  under {TARGET_MS:.0f} ms per frame on one core:      {1000 * ours_total.median:.1f} ms  {'PASS' if ms_ok else 'FAIL'}"
    )
    if args.no_pin:
        print("  (not pinned: the Open3D chain may have used several cores, the targets are for one)")
    print(f"  chains agree: {'PASS' if not problems else 'FAIL'}")
    for p in problems:
        print(f"    {p}")
    return 0 if (ratio_ok and ms_ok and not problems) else 1


if __name__ == "__main__":
    sys.exit(main(ARGS))
