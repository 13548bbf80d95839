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
"""

from __future__ import annotations

import argparse
from pathlib import Path

from stbtools.complete.train import paired_difference
from stbtools.io.documents import FoldScore, read_cross_validation


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+", type=Path)
    args = parser.parse_args()
    pooled: dict[str, tuple[list[FoldScore], list[FoldScore], list[int]]] = {}
    shipped_of: dict[int, tuple[Path, list[float]]] = {}
    for path in args.files:
        report = read_cross_validation(path)
        shipped, *recipes = report.recipes
        scores = [s.cd_l1_mm for s in shipped.scores]
        first = shipped_of.setdefault(report.fold_seed, (path, scores))
        if first[1] != scores:
            print(
                f"{path}: its shipped networks score otherwise than those of {first[0]} (fold seed {report.fold_seed})"
            )
        for recipe in recipes:
            ours, theirs, seeds = pooled.setdefault(recipe.name, ([], [], []))
            ours += recipe.scores
            theirs += shipped.scores
            seeds.append(report.fold_seed)
    print("| recipe | fold seeds | networks | minus shipped, mm (s.e.) | lower |")
    print("|---|---|---|---|---|")
    for name, (ours, theirs, seeds) in sorted(pooled.items()):
        diff = paired_difference(ours, theirs)
        error = "" if diff.standard_error_mm is None else f" ({diff.standard_error_mm:.3f})"
        print(
            f"| {name} | {', '.join(map(str, sorted(seeds)))} | {diff.networks} | {diff.mean_mm:+.3f}{error} | {diff.lower}/{diff.networks} |"
        )
    for fold_seed, (_, scores) in sorted(shipped_of.items()):
        print(f"shipped, fold seed {fold_seed}: mean {sum(scores) / len(scores):.3f} mm over {len(scores)} networks")


if __name__ == "__main__":
    main()
