"""Recall of the built-in colour segmenter on `synth scenes` frames, colour alone against colour
with depth, and the time per frame of each.

A berry counts when at least ``--min-pixels`` of it are visible; it is found when one instance
overlaps it with IoU >= 0.5 and the instance's label is the berry's. An instance that covers no
berry with at least half its pixels is a false detection.

Run by hand, never in CI:

    .venv/bin/python bench/bench_colour_segment.py [--seeds 0:20] [--scenes 5] [--min-pixels 200]
"""

from __future__ import annotations

import argparse
import time
from collections import Counter

from common import single_core

single_core()

import numpy as np

from stbtools.cad import ShapeRanges
from stbtools.colour_segment import segment_by_colour
from stbtools.synth.dataset import make_scene, scene_seed
from stbtools.synth.scene import SceneConfig
from stbtools.synth.sensor import SensorConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0:20", help="first:last+1 dataset seeds (default 0:20)")
    parser.add_argument("--scenes", type=int, default=5, help="scenes per seed (default 5)")
    parser.add_argument("--min-pixels", type=int, default=200, help="visible pixels a berry needs to count")
    args = parser.parse_args()
    first, last = map(int, args.seeds.split(":"))
    found, total, false, seconds = Counter(), Counter(), Counter(), Counter()
    for seed in range(first, last):
        for k in range(args.scenes):
            scene, ideal, frame = make_scene(
                f"{k:06d}", scene_seed(seed, k), SceneConfig(), ShapeRanges(), SensorConfig()
            )
            truths = [(b, ideal.instance_ids == b.id) for b in scene.berries]
            for mode in ("colour", "colour+depth"):
                depth = {"depth_m": frame.depth_m(), "camera": frame.camera} if mode != "colour" else {}
                start = time.perf_counter()
                instances = segment_by_colour(frame.rgb, **depth)
                seconds[mode] += time.perf_counter() - start
                for berry, truth in truths:
                    if truth.sum() < args.min_pixels:
                        continue
                    kind = (mode, berry.label, berry.colour)
                    total[kind] += 1
                    found[kind] += any(
                        i.label == berry.label and (i.mask & truth).sum() >= 0.5 * (i.mask | truth).sum()
                        for i in instances
                    )
                false[mode] += sum(max((i.mask & t).sum() for _, t in truths) < 0.5 * i.mask.sum() for i in instances)
    frames = (last - first) * args.scenes
    print(f"{frames} frames of synth scenes (seeds {first}..{last - 1}), berries with >= {args.min_pixels} visible px")
    print(f"{'segmenter':14} {'ripe':>12} {'unripe':>12} {'(green':>12} {'white)':>12} {'false':>6} {'ms/frame':>9}")
    for mode in ("colour", "colour+depth"):

        def share(*kinds: tuple[str, str], mode: str = mode) -> str:
            hit = sum(found[(mode, *kind)] for kind in kinds)
            of = sum(total[(mode, *kind)] for kind in kinds)
            return f"{hit}/{of} {100 * hit / max(of, 1):3.0f}%"

        unripe = (("unripe", "green"), ("unripe", "white"))
        print(
            f"{mode:14} {share(('ripe', 'red')):>12} {share(*unripe):>12} {share(unripe[0]):>12} "
            f"{share(unripe[1]):>12} {false[mode]:>6} {1e3 * seconds[mode] / frames:9.1f}"
        )
    print(f"ratio of times (depth / colour alone): {seconds['colour+depth'] / seconds['colour']:.2f}")


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
