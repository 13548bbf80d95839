"""The disagreement of independently trained networks as a per-point sigma: each point of one
network's completion, its RMS distance to the other networks' completions of the same partial,
against the point's error, on the 67 published test pairs and on exact-truth synthetic pairs.

    .venv/bin/python bench/bench_network_spread.py OTHER.pt [OTHER2.pt ...] [--weights W.pt]

Unlike `stbtools train --ensemble` (members fine-tuned from one network, its canonical shape
shared, so point i is one point of the berry in every member), networks trained from scratch each
learn their own shape: a point's counterpart in another completion is the nearest point
(`nearest`) or the other surface's plane there (`plane`, which leaves out the sampling offset
along the surface). Printed per set: each network's CD-L1 at the truth's size; the within-berry
Spearman of `residual_point` (the calibration stored beside W), of the spread, and of
`sqrt(residual_point^2 + (g spread)^2)` for a few gains g; the per-berry Spearman of each.
Reporting only: with fold networks (a `train --calibrate-folds` run) every fold pair is unseen by
one network alone, so nothing can be calibrated or chosen on the folds by this.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import single_core

SEED_DATA = Path(__file__).resolve().parents[2] / "shared" / "seed-data"


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("others", type=Path, nargs="+", help="weights files of the other networks")
    p.add_argument("--weights", type=Path, help="the network whose completion is scored (default: the shipped one)")
    p.add_argument("--data", type=Path, default=SEED_DATA)
    p.add_argument("--synthetic", type=int, default=64, help="exact-truth synthetic pairs")
    p.add_argument("--seed", type=int, default=7, help="seed of the synthetic pairs")
    p.add_argument("--gains", default="0.5,1,2,4", help="gains of the spread beside residual_point")
    return p.parse_args()


ARGS = parse_args() if __name__ == "__main__" else None
if ARGS is not None:
    single_core()

import numpy as np
from scipy.spatial import cKDTree

from stbtools.align import make_template
from stbtools.complete.learned import DEFAULT_WEIGHTS, Learned
from stbtools.complete.uncertainty import UncertainLearned, UncertaintyConfig, point_errors, weights_calibrations
from stbtools.metrics import score_completion


def spread_mm(completed: np.ndarray, others: list[np.ndarray]) -> dict[str, np.ndarray]:
    """Each point's RMS distance (mm) to the other completions: to their nearest point, and to the
    tangent plane at that point."""
    nearest, plane = [], []
    for other in others:
        distance, index = cKDTree(other).query(completed)
        offset = completed - other[index]
        nearest.append(distance)
        plane.append(np.abs(np.einsum("ni,ni->n", offset, make_template(other).normals[index])))
    return {name: 1e3 * np.sqrt(np.mean(np.square(d), axis=0)) for name, d in (("nearest", nearest), ("plane", plane))}


def main() -> None:
    import torch

    torch.set_num_threads(1)
    from bench_uncertainty import sigma_spearman, within_spearman
    from bench_weights import sets

    args = ARGS
    assert args is not None
    weights = args.weights or DEFAULT_WEIGHTS
    gains = [float(g) for g in args.gains.split(",")]
    calibration = weights_calibrations(weights)["residual_point"]
    model = UncertainLearned(Learned(weights), UncertaintyConfig(method="residual_point"), calibration)
    others = [Learned(path) for path in args.others]
    for name, (partials, truths, _) in sets(args.data, args.synthetic, args.seed).items():
        done = model.complete_with_sigma(partials)
        completed, sigma = [c for c, _ in done], [s for _, s in done]
        errors = [point_errors(c, t) for c, t in zip(completed, truths)]
        cds = np.array([score_completion(c, t).cd_l1_fps_mm for c, t in zip(completed, truths)])
        theirs = [other.complete(partials) for other in others]
        own = [np.mean([score_completion(c, t).cd_l1_fps_mm for c, t in zip(out, truths)]) for out in theirs]
        print(f"{name}: CD-L1 {cds.mean():.3f} mm; the others {', '.join(f'{x:.3f}' for x in own)}")
        print(
            f"  residual_point: within a berry {within_spearman(sigma, errors):.3f}, per berry {sigma_spearman(sigma, cds):.3f}"
        )
        spreads = [spread_mm(c, [out[i] for out in theirs]) for i, c in enumerate(completed)]
        for kind in ("nearest", "plane"):
            spread = [s[kind] for s in spreads]
            print(
                f"  spread ({kind}, mean {np.mean([s.mean() for s in spread]):.3f} mm): within"
                f" {within_spearman(spread, errors):.3f}, per berry {sigma_spearman(spread, cds):.3f}"
            )
            for g in gains:
                both = [np.sqrt(r**2 + (g * s) ** 2) for r, s in zip(sigma, spread)]
                print(
                    f"    sqrt(residual_point^2 + ({g:g} spread)^2): within {within_spearman(both, errors):.3f},"
                    f" per berry {sigma_spearman(both, cds):.3f}"
                )


if __name__ == "__main__":
    main()
