"""Speed and realism benchmark of ``stbtools synth scenes``.

Run by hand, never in CI:

    .venv/bin/python bench/bench_synth.py [--scenes 20] [--seed 0] [--camera 640x480] [--real DIR]

**Speed.** Whole scenes, every output written (frames, masks, COCO, truth, pairs, USD), through
``synth_scenes`` into a fresh folder, on one core; against, in the same run and for the same
scenes, Open3D's raycaster alone casting the same rays: the same meshes added to a
``RaycastingScene`` and one ``cast_rays`` of the same (h, w) rays. Reported as the ratio of the
median per-scene wall time; the issue's target is at most 3x (printed PASS/FAIL). The raycast time
is also split into building the scene (BVH) and the cast itself.

**Realism.** The statistics of the synthetic partials (``synth stats``) beside those of the real
published test pairs (``--real``, default ``../shared/seed-data/test``), with the share of each
synthetic statistic's 10-90 % range that overlaps the real one.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import single_core


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenes", type=int, default=20, help="scenes to generate (default 20)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--camera", default="640x480", help="camera preset (default 640x480)")
    default_real = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "seed-data", "test")
    p.add_argument("--real", default=os.environ.get("STB_SEED_DATA", default_real), help="folder of real pairs")
    p.add_argument("--no-pin", action="store_true", help="do not pin the process to one CPU")
    return p.parse_args()


ARGS = parse_args() if __name__ == "__main__" else None
if ARGS is not None:
    single_core(pin=not ARGS.no_pin)  # before numpy, OpenCV and Open3D are imported

import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import open3d as o3d

from stbtools.pairs import STAT_NAMES, pair_statistics
from stbtools.synth.dataset import SynthConfig, scene_seed, synthesize_folder
from stbtools.synth.render import camera_rays
from stbtools.synth.scene import SceneConfig, sample_scene


def raycast_only(seed: int, config: SceneConfig, scene_index: int) -> tuple[float, float]:
    """Build + cast times (s) of Open3D alone on the meshes and rays of one dataset scene."""
    rng = np.random.default_rng(scene_seed(seed, scene_index))
    scene = sample_scene(int(rng.integers(2**63)), config)
    rays = o3d.core.Tensor(camera_rays(scene.camera))
    meshes = [(o.mesh.vertices.astype(np.float32), o.mesh.faces.astype(np.uint32)) for o in scene.objects]
    t0 = time.perf_counter()
    raycaster = o3d.t.geometry.RaycastingScene()
    for vertices, faces in meshes:
        raycaster.add_triangles(vertices, faces)
    t1 = time.perf_counter()
    raycaster.cast_rays(rays)
    return t1 - t0, time.perf_counter() - t1


def main(args: argparse.Namespace) -> int:
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    config = SceneConfig(camera=args.camera)
    print(
        f"stbtools synth benchmark: {args.scenes} scenes {args.camera}, seed {args.seed}; Open3D {o3d.__version__}; "
        f"CPUs allowed {cpus}{' (pinned)' if not args.no_pin else ' (NOT pinned)'}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        # imports, pymeshlab/pxr start-up
        synthesize_folder(Path(tmp) / "warm", SynthConfig(count=1, seed=args.seed + 1, scene=config))
        out = Path(tmp) / "ds"
        stamps = [time.perf_counter()]
        outcomes = synthesize_folder(
            out,
            SynthConfig(count=args.scenes, seed=args.seed, scene=config),
            on_outcome=lambda outcome: stamps.append(time.perf_counter()),
        )
        assert all(o.status == "done" for o in outcomes), [o.message for o in outcomes if o.status != "done"]
        scene_s = list(np.diff(stamps))  # one worker: each scene's time from one report to the next
        build, cast = zip(*(raycast_only(args.seed, config, k) for k in range(args.scenes)))
        synthetic = pair_statistics(sorted((out / "pairs").rglob("*.npz")))
        points = [
            b["points"]
            for f in (out / "truth").glob("*.json")
            for b in __import__("json").loads(f.read_text())["berries"]
        ]
    med_scene, med_build, med_cast = (1e3 * statistics.median(v) for v in (scene_s, build, cast))
    print(f"\n{'per scene, ms (median)':<40} {'ms':>8}")
    print(f"{'whole scene, every output written':<40} {med_scene:>8.1f}   ({1e3 / med_scene:.2f} scenes/s)")
    print(f"{'Open3D raycast: build + cast':<40} {med_build + med_cast:>8.1f}")
    print(f"{'  of which cast_rays':<40} {med_cast:>8.1f}")
    ratio_all, ratio_cast = med_scene / (med_build + med_cast), med_scene / med_cast
    print(
        f"\nratio scene / (build + cast) {ratio_all:.2f}x, scene / cast_rays alone {ratio_cast:.2f}x; "
        f"target <= 3x on build + cast: {'PASS' if ratio_all <= 3 else 'FAIL'}"
    )

    print(
        f"\nrealism: filtered visible points per berry p10/p50/p90 {np.percentile(points, [10, 50, 90]).round(0).tolist()}"
    )
    real_dir = Path(args.real)
    real = pair_statistics(sorted(real_dir.glob("*.npz"))) if real_dir.is_dir() else None
    print(f"{'statistic (p10 / p50 / p90)':<48} {'synthetic':>22} {'real' if real else '':>22}  overlap")
    for key in STAT_NAMES:
        s = np.percentile(synthetic[key], [10, 50, 90])
        line = f"{key:<48} {' / '.join(f'{v:.3g}' for v in s):>22}"
        if real is not None:
            r = np.percentile(real[key], [10, 50, 90])
            if s[2] > s[0]:
                overlap = max(0.0, min(s[2], r[2]) - max(s[0], r[0])) / (s[2] - s[0])
            else:  # a constant statistic overlaps when it lies in the real range
                overlap = float(r[0] <= s[0] <= r[2])
            line += f" {' / '.join(f'{v:.3g}' for v in r):>22}  {overlap:.0%}"
        print(line)
    if real is not None:
        # The real partial_to_gt includes the manual labels' placement error, which exact synthetic
        # labels do not have: against the template fitted to each real partial instead, what is
        # left is sensor noise and the template's shape mismatch.
        from stbtools.align import AlignConfig, align_template, load_template
        from stbtools.io.clouds import read_pair
        from stbtools.metrics import nearest_distances

        template = load_template(real_dir.parent / "template" / "strawberry_fruit.xyz")
        fitted = []
        for path in sorted(real_dir.glob("*.npz")):
            partial = read_pair(path).partial
            fit = align_template(partial, template, AlignConfig(depth_bias_m=0.0)).apply(template)  # the raw points
            fitted.append(1e3 * nearest_distances(partial, fit)[0].mean())
        r, s = np.percentile(fitted, [10, 50, 90]), np.percentile(synthetic["partial_to_gt_mm"], [10, 50, 90])
        overlap = max(0.0, min(s[2], r[2]) - max(s[0], r[0])) / (s[2] - s[0])
        print(
            f"{'partial_to_gt_mm, real against a fitted template':<48} {' / '.join(f'{v:.3g}' for v in s):>22}"
            f" {' / '.join(f'{v:.3g}' for v in r):>22}  {overlap:.0%}"
        )
    return 0 if ratio_all <= 3 else 1


if __name__ == "__main__":
    sys.exit(main(ARGS))
