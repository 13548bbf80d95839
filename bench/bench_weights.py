"""Weights files side by side, each with the calibrations stored beside it (nothing is refitted):
completion and sigma on the 67 published test pairs and on exact-truth synthetic pairs.

    .venv/bin/python bench/bench_weights.py W.pt [W2.pt ...] [--methods residual_point,residual] [--json F]

The first file is the baseline (default: only the shipped weights). Per weights: CD-L1 at the
truth's size (mean, median), F-score at 1 mm; per method: the 50/80/95 % coverage, the Spearman
across berries of mean sigma and CD-L1, and the within-berry Spearman of each point's sigma
against its error (bench_uncertainty.py's definitions). The per-berry Spearman comes with its 95 %
interval over resamples of the berries (the 67 test pairs are 39 berries: a translated copy goes
with its berry), and each file's difference from the first with the interval of the same
resamples. The test pairs are for reporting: nothing here chooses anything.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import single_core

SEED_DATA = Path(__file__).resolve().parents[2] / "shared" / "seed-data"


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("weights", type=Path, nargs="*", help="weights files (default: the shipped ones)")
    p.add_argument("--data", type=Path, default=SEED_DATA)
    p.add_argument("--methods", default="residual_point,residual", help="stored calibrations to score")
    p.add_argument("--synthetic", type=int, default=64, help="exact-truth synthetic pairs")
    p.add_argument("--seed", type=int, default=7, help="seed of the synthetic pairs")
    p.add_argument("--draws", type=int, default=4000, help="bootstrap resamples of the berries")
    p.add_argument("--json", type=Path, help="write every number here")
    return p.parse_args()


ARGS = parse_args() if __name__ == "__main__" else None
if ARGS is not None:
    single_core()

import numpy as np

from stbtools.complete.learned import DEFAULT_WEIGHTS, Learned
from stbtools.complete.uncertainty import (
    LEVELS,
    UncertainLearned,
    UncertaintyConfig,
    point_errors,
    weights_calibrations,
)
from stbtools.metrics import score_completion, spearman
from stbtools.pairs import load_pairs


def sets(data: Path, synthetic: int, seed: int) -> dict[str, tuple[list, list, list]]:
    """{name: (partials, truths, berries)}: the published test pairs and exact-truth synthetic pairs
    (each its own berry)."""
    import bench_floor

    test = load_pairs([data / "test"])
    made = bench_floor.synthetic_pairs(bench_floor.published_template(data), synthetic, seed)
    return {
        "test": (list(test.partials), list(test.completes), [str(g) for g in test.groups]),
        "exact truth": ([p["partial"] for p in made], [p["truth"] for p in made], [str(k) for k in range(len(made))]),
    }


def berry_resamples(berries: list, draws: int, seed: int = 0) -> list[np.ndarray]:
    """Pair indices of ``draws`` bootstrap resamples of the berries (with replacement, each berry
    with all its pairs), the same for every weights file so that their differences pair."""
    labels = np.array(berries)
    names = sorted(set(berries))
    members = {name: np.flatnonzero(labels == name) for name in names}
    rng = np.random.default_rng(seed)
    return [np.concatenate([members[n] for n in rng.choice(names, len(names))]) for _ in range(draws)]


def resampled_spearman(mean_sigma: np.ndarray, cds: np.ndarray, resamples: list[np.ndarray]) -> np.ndarray:
    """The per-berry Spearman of each resample (NaN where undefined)."""
    rhos = [spearman(mean_sigma[pick], cds[pick]) for pick in resamples]
    return np.array([np.nan if r is None else r for r in rhos])


def score(weights: Path, data: dict, methods: list[str], resamples: dict) -> dict:
    """Every number of one weights file; ``resamples`` per set (:func:`berry_resamples`)."""
    from bench_uncertainty import sigma_spearman, within_spearman

    learned, stored = Learned(weights), weights_calibrations(weights)
    out: dict = {}
    for name, (partials, truths, _) in data.items():
        completed = learned.complete(partials)
        scores = [score_completion(c, t) for c, t in zip(completed, truths)]
        cds = np.array([s.cd_l1_fps_mm for s in scores])
        row: dict = {
            "cd_l1_mm": float(cds.mean()),
            "cd_l1_median_mm": float(np.median(cds)),
            "f_score_1mm": float(np.mean([s.fscore[s.thresholds_mm.index(1.0)] for s in scores])),
        }
        for method in methods:
            if method not in stored:
                continue
            model = UncertainLearned(learned, UncertaintyConfig(method=method), stored[method])  # type: ignore[arg-type]
            done = model.complete_with_sigma(partials)
            errors = [point_errors(c, t) for (c, _), t in zip(done, truths)]
            sigmas = [s for _, s in done]
            hits = [np.concatenate([e <= stored[method].bound(s, q) for e, s in zip(errors, sigmas)]) for q in LEVELS]
            draws = resampled_spearman(np.array([s.mean() for s in sigmas]), cds, resamples[name])
            row[method] = {
                "coverage": [100 * float(h.mean()) for h in hits],
                "spearman_sigma_cd_l1": sigma_spearman(sigmas, cds),
                "spearman_resamples": draws.tolist(),
                "spearman_interval_95": np.nanpercentile(draws, [2.5, 97.5]).tolist(),
                "within_berry_spearman": within_spearman(sigmas, errors),
            }
        out[name] = row
    return out


def main() -> None:
    import torch

    torch.set_num_threads(1)
    if not (ARGS.data / "test").is_dir():
        sys.exit(f"no published pairs at {ARGS.data}")
    weights = ARGS.weights or [DEFAULT_WEIGHTS]
    data = sets(ARGS.data, ARGS.synthetic, ARGS.seed)
    methods = ARGS.methods.split(",")
    resamples = {name: berry_resamples(berries, ARGS.draws) for name, (_, _, berries) in data.items()}
    results = {str(w): score(w, data, methods, resamples) for w in weights}
    for name in data:
        print(f"\n{name} ({len(data[name][0])} pairs)")
        for w, rows in results.items():
            row = rows[name]
            print(
                f"  {w}: CD-L1 {row['cd_l1_mm']:.3f} mm (median {row['cd_l1_median_mm']:.3f}),"
                f" F@1mm {row['f_score_1mm']:.3f}"
            )
            for method in methods:
                if method in row:
                    m = row[method]
                    low, high = m["spearman_interval_95"]
                    print(
                        f"    {method}: coverage {'/'.join(f'{c:.0f}' for c in m['coverage'])} %,"
                        f" Spearman per berry {m['spearman_sigma_cd_l1']:.2f} (95 % over berries {low:.2f} to"
                        f" {high:.2f}), within berry {m['within_berry_spearman']:.2f}"
                    )
        if len(results) > 1:
            base, *rest = results.values()
            for w, rows in zip(list(results)[1:], rest):
                print(f"  CD-L1 ratio {w} / {weights[0]}: {rows[name]['cd_l1_mm'] / base[name]['cd_l1_mm']:.3f}")
                for method in methods:
                    if method in rows[name] and method in base[name]:
                        diff = (
                            np.array(rows[name][method]["spearman_resamples"])
                            - base[name][method]["spearman_resamples"]
                        )
                        low, high = np.nanpercentile(diff, [2.5, 97.5])
                        print(
                            f"    {method}: per-berry Spearman minus the first's, 95 % over berries {low:+.2f} to {high:+.2f}"
                        )
    if ARGS.json:
        ARGS.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
