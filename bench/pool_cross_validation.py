"""Pool the cross-validations of several runs (other ``--seed``: other partitions of the berries)
into one paired comparison of each recipe against the shipped networks of its own runs.

    PYTHONPATH=. python bench/pool_cross_validation.py docs/cross-validation/*.json

Each ``cross-validation.json`` of ``stbtools train --folds`` pairs its recipe's networks with its
shipped ones (same fold, same seed); the pairs of every file with that recipe are pooled
(:func:`stbtools.complete.train.paired_difference`). Prints a Markdown table (recipe, fold seeds,
networks, mean difference from shipped in mm with its standard error, networks lower) and the
shipped recipe's mean per fold seed. Shipped networks of one fold seed in several files are the
same networks when one version of stbtools trained them (training is seeded); a file whose shipped
scores differ from another's of its fold seed is named (its differences still pair within it).

``--against RECIPE`` compares every other recipe with that one instead (the networks of the same
fold seed, fold and training seed, from whichever files hold them): how a recipe is judged once
the one shipped is no longer the defaults, e.g. ``--against +fused-views``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from stbtools.complete.train import paired_difference
from stbtools.io.documents import FoldScore, read_cross_validation


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+", type=Path)
    parser.add_argument("--against", metavar="RECIPE", help="compare with this recipe, not the shipped networks")
    args = parser.parse_args()
    reports = [(path, read_cross_validation(path)) for path in args.files]
    # The reference networks by (fold seed, fold, training seed): the reference recipe's anywhere.
    reference = {
        (report.fold_seed, s.fold, s.seed): s
        for _, report in reports
        for recipe in report.recipes
        if recipe.name == args.against
        for s in recipe.scores
    }
    if args.against and not reference:
        parser.error(f"no recipe {args.against!r} in the files")
    pooled: dict[str, tuple[list[FoldScore], list[FoldScore], list[int]]] = {}
    shipped_of: dict[int, tuple[Path, list[float]]] = {}
    for path, report in reports:
        shipped, *recipes = report.recipes
        scores = [s.cd_l1_mm for s in shipped.scores]
        first = shipped_of.setdefault(report.fold_seed, (path, scores))
        if first[1] != scores:
            print(
                f"{path}: its shipped networks score otherwise than those of {first[0]} (fold seed {report.fold_seed})"
            )
        for recipe in recipes if not args.against else [r for r in report.recipes if r.name != args.against]:
            ours, theirs, seeds = pooled.setdefault(recipe.name, ([], [], []))
            if not args.against:
                ours += recipe.scores
                theirs += shipped.scores
                seeds.append(report.fold_seed)
            elif report.fold_seed not in seeds:  # else the same networks again (the shipped ones of another run)
                paired = [s for s in recipe.scores if (report.fold_seed, s.fold, s.seed) in reference]
                ours += paired
                theirs += [reference[(report.fold_seed, s.fold, s.seed)] for s in paired]
                seeds.extend([report.fold_seed] if paired else [])
    versus = args.against or "shipped"
    print(f"| recipe | fold seeds | networks | minus {versus}, mm (s.e.) | lower |")
    print("|---|---|---|---|---|")
    for name, (ours, theirs, seeds) in sorted(pooled.items()):
        if not ours:
            continue
        diff = paired_difference(ours, theirs)
        error = "" if diff.standard_error_mm is None else f" ({diff.standard_error_mm:.3f})"
        print(
            f"| {name} | {', '.join(map(str, sorted(seeds)))} | {diff.networks} | {diff.mean_mm:+.3f}{error} | {diff.lower}/{diff.networks} |"
        )
    for fold_seed, (_, scores) in sorted(shipped_of.items()):
        print(f"shipped, fold seed {fold_seed}: mean {sum(scores) / len(scores):.3f} mm over {len(scores)} networks")


if __name__ == "__main__":
    main()
