"""Two recipes compared on the same folds at their full training length: the fold networks of two
`stbtools train DATASET... OUT --val-fraction 0 --calibrate-folds K` runs, each scored on the
pairs that both runs' fold k held out.

    .venv/bin/python bench/compare_calibration_folds.py REFERENCE OTHER DATASET... [--json F]

`stbtools train` deals each dataset folder's berries to the folds in turn, the first folder first
(`stbtools.pairs.folds_by_group`), so two runs with the same first DATASET, `--seed`, `--folds` and
label gap hold out the same berries of it whatever else they trained on:
`../shared/seed-data/train` alone, and followed by a folder of fused views, for example. The
pairs scored are those of the folders both runs held out pairs of; a fold whose two networks held
out different pairs of those folders is refused (the runs are not paired). Only the folds both runs finished are
compared, so a run whose other folds still train can be looked at. DATASET: every folder either
run trained on, so that the logs' stems resolve.

Per fold: the pairs scored, each run's mean CD-L1 at the truth's size, and OTHER minus REFERENCE;
then the mean difference, its standard error over the folds and the folds on which OTHER is lower,
and the mean difference over every scored pair with its 95 % interval over resamples of the
berries (a berry's translated copies go with it; the interval holds the networks fixed, so it
leaves out what another training seed would change, which the folds' standard error keeps).
`train --folds` asks the same question at any length but trains both recipes; here the networks
are the ones each run's calibration trained anyway (the final model's length, 400 epochs by
default), so a recipe question at that length costs no training beyond the runs themselves.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import single_core


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("reference", type=Path, help="a `train --calibrate-folds` output folder")
    p.add_argument("other", type=Path, help="another, on the same folds")
    p.add_argument("datasets", type=Path, nargs="+", help="every DATASET folder either run trained on")
    p.add_argument("--draws", type=int, default=4000, help="bootstrap resamples of the berries")
    p.add_argument("--json", type=Path, help="write every number here")
    return p.parse_args()


ARGS = parse_args() if __name__ == "__main__" else None
if ARGS is not None:
    single_core()

import numpy as np
from bench_weights import berry_resamples

from stbtools.complete.learned import Learned
from stbtools.complete.train import calibration_fold_networks, paired_difference
from stbtools.errors import InputError
from stbtools.io.documents import FoldScore
from stbtools.metrics import score_completion
from stbtools.pairs import load_pairs


def folder(stem: str) -> str:
    return stem.rsplit("/", 1)[0]


def paired_folds(reference: Path, other: Path) -> list[tuple[int, int, Path, Path, list[str]]]:
    """Per fold both runs finished: its number, the networks' training seed, both weights files and
    the stems they score (held out by both)."""
    first, second = (
        {int(w.parent.name): (w, log) for w, log in calibration_fold_networks(run)} for run in (reference, other)
    )
    common = sorted(first.keys() & second.keys())
    if not common:
        sys.exit(f"error: {reference} and {other} have no finished fold network of the same fold")
    first_folders, second_folders = (
        {folder(s) for k in common for s in run[k][1].val_samples} for run in (first, second)
    )
    shared = first_folders & second_folders
    folds = []
    for k in common:
        (a, log_a), (b, log_b) = first[k], second[k]
        scored = [s for s in log_a.val_samples if folder(s) in shared]
        if scored != [s for s in log_b.val_samples if folder(s) in shared]:
            sys.exit(f"error: fold {k}: the two runs held out different pairs of {sorted(shared)}: not the same folds")
        if log_a.seed != log_b.seed:
            sys.exit(f"error: fold {k}: the networks trained with seeds {log_a.seed} and {log_b.seed}: not paired")
        folds.append((k, log_a.seed, a, b, scored))
    return folds


def main() -> None:
    import torch

    torch.set_num_threads(1)
    args = ARGS
    assert args is not None
    try:
        pairs = load_pairs(args.datasets)
        folds = paired_folds(args.reference, args.other)
    except InputError as bad:
        sys.exit(f"error: {bad}")
    by_stem = {stem: i for i, stem in enumerate(pairs.stems)}
    rows: list[dict] = []
    by_pair: list[float] = []
    berries: list[str] = []
    scores: tuple[list[FoldScore], list[FoldScore]] = ([], [])
    print(f"{'fold':>4s} {'pairs':>5s} {'reference':>9s} {'other':>7s} {'other - reference':>17s}")
    for k, seed, a, b, stems in folds:
        index = [by_stem[s] for s in stems]
        partials, truths = [pairs.partials[i] for i in index], [pairs.completes[i] for i in index]
        cds = [
            [score_completion(c, t).cd_l1_fps_mm for c, t in zip(Learned(w).complete(partials), truths)] for w in (a, b)
        ]
        by_pair.extend(np.subtract(cds[1], cds[0]))
        berries.extend(pairs.groups[i] for i in index)
        for run, cd in zip(scores, cds):
            run.append(FoldScore(k, seed, len(index), float(np.mean(cd))))
        means = [run[-1].cd_l1_mm for run in scores]
        rows.append({"fold": k, "pairs": len(index), "reference_mm": means[0], "other_mm": means[1]})
        print(f"{k:4d} {len(index):5d} {means[0]:9.3f} {means[1]:7.3f} {means[1] - means[0]:+17.3f}")
    paired = paired_difference(scores[1], scores[0])
    error = "-" if paired.standard_error_mm is None else f"{paired.standard_error_mm:.3f}"
    print(
        f"other minus reference: {paired.mean_mm:+.3f} mm (s.e. {error}), lower on {paired.lower} of"
        f" {paired.networks} folds"
    )
    pair_differences = np.array(by_pair)
    draws = [pair_differences[pick].mean() for pick in berry_resamples(berries, args.draws)]
    interval = np.percentile(draws, [2.5, 97.5])
    print(
        f"over the {len(by_pair)} pairs: {pair_differences.mean():+.3f} mm, 95 % over resamples of the"
        f" {len(set(berries))} berries {interval[0]:+.3f} to {interval[1]:+.3f}"
    )
    if args.json:
        summary = {
            "difference_mm": paired.mean_mm,
            "standard_error_mm": paired.standard_error_mm,
            "lower_folds": paired.lower,
            "pair_difference_mm": float(pair_differences.mean()),
            "pair_difference_interval_95_mm": interval.tolist(),
            "berries": len(set(berries)),
        }
        args.json.write_text(json.dumps({"folds": rows} | summary, indent=2) + "\n")


if __name__ == "__main__":
    main()
