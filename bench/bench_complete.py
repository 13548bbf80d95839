"""Completion benchmark: every method on the published test pairs, accuracy and time per berry,
measured together in one run; and robustness to extra occlusion (``synth occlude`` coverages).

    .venv/bin/python bench/bench_complete.py [--data ../shared/seed-data/test] [--no-pin]

Targets (issue 6): the default method's mean CD-L1 at most 1.0 mm (published: PointAttN 1.10 mm,
DeepSDF-based 2.42, CoRe 2.67, partial alone 6.43); template at most 50 ms per berry on one core;
learned at most 20 ms per berry in batches (the published PointAttN: about 0.77 s per berry here);
mean CD-L1 growing by at most 30 percent at coverages 0.1 to 0.4.

CD-L1 falls as a completion gets denser, so each method's points per berry are printed, and CD-L1
also at the ground truth's size (farthest-point sampled to its 893 points): the published PointAttN
evaluation's protocol, the one its 1.10 mm compares with.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import single_core


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "seed-data" / "test")
    p.add_argument("--coverages", default="0.1,0.2,0.3,0.4", help="extra occlusion shares to test")
    p.add_argument("--no-pin", action="store_true", help="do not pin the process to one CPU")
    return p.parse_args()


ARGS = parse_args() if __name__ == "__main__" else None
if ARGS is not None:
    single_core(pin=not ARGS.no_pin)  # before numpy and torch are imported

import numpy as np

from stbtools.complete import METHODS, CompleteConfig, make_completer
from stbtools.complete.learned import Learned
from stbtools.io.clouds import read_pair
from stbtools.metrics import score_completion
from stbtools.synth.occlude import occluded


def score(method, partials, truths) -> tuple[float, float, float, float]:
    """(mean CD-L1 mm, ms per berry, mean CD-L1 at the ground truth's size mm, mean points per
    completion) of one call on all partials."""
    start = time.perf_counter()
    completed = method.complete(partials)
    ms = (time.perf_counter() - start) / len(partials) * 1000
    scores = [score_completion(c, t) for c, t in zip(completed, truths)]
    return (
        float(np.mean([s.cd_l1_mm for s in scores])),
        ms,
        float(np.mean([s.cd_l1_fps_mm for s in scores])),
        float(np.mean([len(c) for c in completed])),
    )


def main() -> None:
    files = sorted(ARGS.data.glob("*.npz"))
    if not files:
        sys.exit(f"no published pairs at {ARGS.data}")
    pairs = [read_pair(f) for f in files]
    partials, truths = [p.partial for p in pairs], [p.complete for p in pairs]
    if hasattr(os, "sched_getaffinity"):
        import torch

        torch.set_num_threads(len(os.sched_getaffinity(0)))
    print(f"completion benchmark: {len(pairs)} pairs from {ARGS.data}, CPUs {sorted(os.sched_getaffinity(0))}")
    default = next(iter(METHODS))  # the complete command's default
    methods = {name: make_completer(CompleteConfig(name)) for name in METHODS}  # type: ignore[arg-type]
    methods["learned"].complete(partials[:2])  # warm up torch
    rows = {name: score(method, partials, truths) for name, method in methods.items()}
    batch_one = Learned(batch_size=1)
    learned_single = score(batch_one, partials, truths)[1]
    print(f"\n{'method':<18}{'mean CD-L1 mm':>15}{'at GT size':>15}{'points':>9}{'ms per berry':>15}")
    for name, (cd, ms, cd_published, points) in sorted(rows.items(), key=lambda r: r[1][0]):
        print(f"{name:<18}{cd:>15.3f}{cd_published:>15.3f}{points:>9.0f}{ms:>15.2f}")
    print(f"{'learned, batch 1':<18}{'':>39}{learned_single:>15.2f}")
    coverages = [float(c) for c in ARGS.coverages.split(",")]
    print(f"\nextra occlusion, method {default}: mean CD-L1 mm (growth)")
    base = rows[default][0]
    worst = 0.0
    for coverage in coverages:
        cut = []
        for k, p in enumerate(partials):
            keep = occluded(p, coverage, np.random.default_rng([k, int(coverage * 100)]))
            cut.append(p[keep])
        cd = score(methods[default], cut, truths)[0]
        worst = max(worst, cd / base - 1)
        print(f"  coverage {coverage:.1f}: {cd:.3f} ({(cd / base - 1) * 100:+.0f} %)")
    print("\ntargets")
    verdict = lambda ok: "PASS" if ok else "FAIL"  # noqa: E731
    print(f"  default ({default}) mean CD-L1 <= 1.0 mm: {base:.3f}  {verdict(base <= 1.0)}")
    print(f"  (at the ground truth's size, the published protocol: {rows[default][2]:.3f} mm; PointAttN 1.10)")
    print(f"  template <= 50 ms per berry: {rows['template'][1]:.1f}  {verdict(rows['template'][1] <= 50)}")
    print(f"  {default} <= 20 ms per berry in batches: {rows[default][1]:.2f}  {verdict(rows[default][1] <= 20)}")
    print(f"  growth under extra occlusion <= 30 %: {worst * 100:.0f} %  {verdict(worst <= 0.3)}")


if __name__ == "__main__":
    main()
