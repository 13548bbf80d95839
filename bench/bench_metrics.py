"""Speed benchmark of ``stbtools.metrics.nearest_distances`` against Open3D and plain cKDTree.

Run by hand, never in CI:

    .venv/bin/python bench/bench_metrics.py [--points 16384] [--repeats 30] [--seed 0]

Two clouds of ``--points`` points each, uniformly on two slightly different spheres (radius 20 mm
and 20.5 mm, centres 0.5 mm apart: a berry and its completion). Each contender computes the
nearest distances in both directions on the same clouds, in the same run, interleaved (one call of
each per round, so that a busy machine slows them alike):

- **stbtools**: ``nearest_distances(a, b)``;
- **Open3D**: ``a.compute_point_cloud_distance(b)`` and ``b.compute_point_cloud_distance(a)`` on
  ``PointCloud`` objects built once beforehand (their construction is not timed);
- **cKDTree**: ``cKDTree(b).query(a, workers=1)`` and ``cKDTree(a).query(b, workers=1)``, defaults.

The process pins itself to one CPU before importing numpy or Open3D (Open3D 0.20 uses TBB, which
ignores ``OMP_NUM_THREADS`` but respects the CPU affinity; see bench_denoise_segment.py); the
"cores" column (CPU time / wall time) shows 1.00 when that worked. All three must agree to 1e-12 m.

Target (from the issue): stbtools no slower than Open3D (median wall time). Exit status 1 if it is
slower or the results disagree.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import single_core


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--points", type=int, default=16384, help="points in each cloud (default 16384)")
    p.add_argument("--repeats", type=int, default=30, help="timed rounds (default 30)")
    p.add_argument("--seed", type=int, default=0, help="seed of the clouds (default 0)")
    p.add_argument("--no-pin", action="store_true", help="do not pin the process to one CPU")
    return p.parse_args()


ARGS = parse_args() if __name__ == "__main__" else None
if ARGS is not None:
    single_core(pin=not ARGS.no_pin)  # before numpy, OpenCV and Open3D are imported

import statistics
import time

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from stbtools.metrics import nearest_distances

RADIUS_M = 0.020


def sphere(rng: np.random.Generator, n: int, radius_m: float, centre_m: tuple[float, float, float]) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return radius_m * v / np.linalg.norm(v, axis=1, keepdims=True) + centre_m


def main(args: argparse.Namespace) -> int:
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    print(
        f"stbtools metrics benchmark: {args.points} vs {args.points} points, seed {args.seed}, "
        f"{args.repeats} rounds; Open3D {o3d.__version__}; CPUs allowed {cpus} of {os.cpu_count()}"
        f"{' (pinned)' if not args.no_pin else ' (NOT pinned)'}"
    )
    rng = np.random.default_rng(args.seed)
    a = sphere(rng, args.points, RADIUS_M, (0.0, 0.0, 0.0))
    b = sphere(rng, args.points, RADIUS_M + 0.0005, (0.0005, 0.0, 0.0))
    pa = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(a))
    pb = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(b))

    contenders = {
        "stbtools nearest_distances": lambda: nearest_distances(a, b),
        "Open3D compute_point_cloud_distance": lambda: (
            np.asarray(pa.compute_point_cloud_distance(pb)),
            np.asarray(pb.compute_point_cloud_distance(pa)),
        ),
        "cKDTree defaults": lambda: (cKDTree(b).query(a, workers=1)[0], cKDTree(a).query(b, workers=1)[0]),
    }

    results = {name: f() for name, f in contenders.items()}  # also the warm-up
    ref = results["cKDTree defaults"]
    errors = {name: max(np.abs(r[0] - ref[0]).max(), np.abs(r[1] - ref[1]).max()) for name, r in results.items()}
    print("max |difference| to cKDTree defaults: " + ", ".join(f"{n.split()[0]} {e:.1e} m" for n, e in errors.items()))

    wall = {name: [] for name in contenders}
    cpu = {name: [] for name in contenders}
    for _ in range(args.repeats):
        for name, f in contenders.items():
            w0, c0 = time.perf_counter(), time.process_time()
            f()
            wall[name].append(time.perf_counter() - w0)
            cpu[name].append(time.process_time() - c0)

    med = {name: 1000.0 * statistics.median(w) for name, w in wall.items()}
    print(f"\n{'ms, both directions (wall)':<38} {'median':>8} {'min':>8} {'cores':>6} {'/ stbtools':>11}")
    for name in contenders:
        print(
            f"{name:<38} {med[name]:>8.2f} {1000 * min(wall[name]):>8.2f} "
            f"{sum(cpu[name]) / sum(wall[name]):>6.2f} {med[name] / med['stbtools nearest_distances']:>10.2f}x"
        )

    ours, theirs = med["stbtools nearest_distances"], med["Open3D compute_point_cloud_distance"]
    speed_ok = ours <= theirs
    agree = max(errors.values()) <= 1e-12
    print("\ntargets")
    print(
        f"  no slower than Open3D: {ours:.2f} ms vs {theirs:.2f} ms "
        f"(Open3D / stbtools {theirs / ours:.2f}x)  {'PASS' if speed_ok else 'FAIL'}"
    )
    print(f"  results agree to 1e-12 m: {'PASS' if agree else 'FAIL'}")
    if args.no_pin:
        print("  (not pinned: Open3D may have used several cores, the target is for one)")
    return 0 if (speed_ok and agree) else 1


if __name__ == "__main__":
    sys.exit(main(ARGS))
