"""What ranks a berry's CD-L1 besides its sigma: per-berry quantities on out-of-fold completions and
on the published test pairs.

    .venv/bin/python bench/bench_berry_sigma.py OUT DATASET... [--draws 2000]

OUT is a run of ``stbtools train DATASET... OUT --val-fraction 0 --calibrate-folds K`` (the same
DATASET folders): each fold network completes the pairs its log names as held out (it never
trained on them), the final model ``OUT/posenet.pt`` the 67 test pairs. Per pair: ``sigma``, the
mean of ``residual_point``'s sigma as the stored calibration gives it (what the per-berry Spearman
of docs/complete.md ranks by); ``residual``, the partial's trimmed mean distance to the
completion; ``seen_2mm`` and ``seen_4mm``, the share of completed points within 2 or 4 mm of the
partial; ``middle_extent``, the partial's standard deviation along its middle principal axis.
Each one's Spearman against CD-L1 (at the truth's size) on the real out-of-fold berries, the other
out-of-fold pairs and the test pairs; then ``log CD-L1 ~ log sigma + seen_2mm`` fitted by least
squares, cross-fitted on the folds (each fold's pairs predicted by a fit to the others) and, for the
test pairs, on every out-of-fold pair, with the 95 % interval over resamples of the berries of its
Spearman minus sigma's. Nothing here is shipped: it says whether a per-berry term beyond sigma is
worth it (docs/uncertainty-research.md).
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
    p.add_argument("out", type=Path, help="a `train --calibrate-folds` output folder")
    p.add_argument("datasets", type=Path, nargs="+", help="the DATASET folders it trained on")
    p.add_argument("--data", type=Path, default=SEED_DATA, help="the published seed data (its test/)")
    p.add_argument("--draws", type=int, default=2000, help="bootstrap resamples of the berries")
    return p.parse_args()


ARGS = parse_args() if __name__ == "__main__" else None
if ARGS is not None:
    single_core()

import numpy as np
from bench_weights import berry_resamples, resampled_spearman
from scipy.spatial import cKDTree

from stbtools.complete.learned import Learned
from stbtools.complete.train import calibration_fold_networks
from stbtools.complete.uncertainty import UncertainLearned, UncertaintyConfig, weights_calibrations
from stbtools.metrics import score_completion, spearman
from stbtools.pairs import load_pairs, subset

FEATURES = ("sigma", "residual", "seen_2mm", "seen_4mm", "middle_extent")


def features(weights: Path, calibration, partials: list, truths: list) -> list[dict]:
    """Per pair: every feature of the module docstring and ``cd`` (CD-L1 at the truth's size, mm);
    sigma by ``calibration`` (the final model's, which was fitted on the fold networks)."""
    model = UncertainLearned(Learned(weights), UncertaintyConfig(), calibration)
    rows = []
    for partial, truth, (completed, sigma) in zip(partials, truths, model.complete_with_sigma(partials)):
        to_completion = np.sort(cKDTree(completed).query(partial)[0]) * 1e3
        to_partial = cKDTree(partial).query(completed)[0] * 1e3
        spread = np.sqrt(np.linalg.eigvalsh(np.cov((partial - partial.mean(axis=0)).T)))
        rows.append(
            {
                "sigma": float(sigma.mean()),
                "residual": float(to_completion[: max(1, int(0.9 * len(to_completion)))].mean()),
                "seen_2mm": float(np.mean(to_partial < 2.0)),
                "seen_4mm": float(np.mean(to_partial < 4.0)),
                "middle_extent": float(spread[1] * 1e3),
                "cd": score_completion(completed, truth).cd_l1_fps_mm,
            }
        )
    return rows


def design(rows: list[dict]) -> np.ndarray:
    return np.column_stack([np.ones(len(rows)), np.log([r["sigma"] for r in rows]), [r["seen_2mm"] for r in rows]])


def fit(rows: list[dict]) -> np.ndarray:
    return np.linalg.lstsq(design(rows), np.log([r["cd"] for r in rows]), rcond=None)[0]


def main() -> None:
    import torch

    torch.set_num_threads(1)
    if not (ARGS.data / "test").is_dir():
        sys.exit(f"no published test pairs at {ARGS.data}")
    pairs = load_pairs(ARGS.datasets)
    calibration = weights_calibrations(ARGS.out / "posenet.pt")["residual_point"]
    by_stem = {stem: i for i, stem in enumerate(pairs.stems)}
    rows: list[dict] = []
    networks = calibration_fold_networks(ARGS.out)
    for k, (weights, log) in enumerate(networks):
        part = subset(pairs, [by_stem[s] for s in log.val_samples])
        for stem, group, row in zip(
            part.stems, part.groups, features(weights, calibration, part.partials, part.completes)
        ):
            rows.append(
                row | {"set": "folds, real" if stem.startswith("train/") else "folds, other", "fold": k, "berry": group}
            )
    test = load_pairs([ARGS.data / "test"])
    for group, row in zip(test.groups, features(ARGS.out / "posenet.pt", calibration, test.partials, test.completes)):
        rows.append(row | {"set": "test", "fold": -1, "berry": group})
    sets = {name: [r for r in rows if r["set"] == name] for name in ("folds, real", "folds, other", "test")}
    print("Spearman against CD-L1 per pair:", " | ".join(f"{n} ({len(v)})" for n, v in sets.items()))
    for feature in FEATURES:
        rhos = [spearman([r[feature] for r in v], [r["cd"] for r in v]) for v in sets.values()]
        print(f"  {feature:14s}" + "".join(f"{'-' if r is None else f'{r:+.3f}':>10s}" for r in rhos))
    folded = [r for r in rows if r["fold"] >= 0]
    for k in range(len(networks)):  # cross-fitted: each fold's pairs predicted by the others' fit
        mine = [r for r in folded if r["fold"] == k]
        for r, p in zip(mine, design(mine) @ fit([r for r in folded if r["fold"] != k])):
            r["combined"] = float(p)
    for r, p in zip(sets["test"], design(sets["test"]) @ fit(folded)):
        r["combined"] = float(p)
    print(f"log CD-L1 ~ log sigma + seen_2mm, coefficients on every fold pair: {np.round(fit(folded), 3).tolist()}")
    for name in ("folds, real", "test"):
        v = sets[name]
        resamples = berry_resamples([str(r["berry"]) for r in v], ARGS.draws)
        cds = np.array([r["cd"] for r in v])
        alone = resampled_spearman(np.array([r["sigma"] for r in v]), cds, resamples)
        both = resampled_spearman(np.array([r["combined"] for r in v]), cds, resamples)
        low, high = np.nanpercentile(both - alone, [2.5, 97.5])
        print(
            f"  {name}: sigma {spearman([r['sigma'] for r in v], cds):.3f}, combined"
            f" {spearman([r['combined'] for r in v], cds):.3f}; combined minus sigma, 95 % over"
            f" {len(set(map(str, (r['berry'] for r in v))))} berries: {low:+.3f} to {high:+.3f}"
        )


if __name__ == "__main__":
    main()
