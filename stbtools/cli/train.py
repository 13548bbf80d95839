"""`stbtools train DATASET... OUT`: train the learned completion method."""

from __future__ import annotations

from pathlib import Path

import typer

from stbtools.cli.common import batch_progress, console, out, printable, reports_errors, typer_app
from stbtools.complete.learned import NetConfig
from stbtools.complete.train import (
    CALIBRATION_FOLDS_DIR,
    Recipe,
    TrainConfig,
    cross_validate,
    train,
    train_cross_fitted,
    train_ensemble,
)
from stbtools.config import cli_options
from stbtools.errors import ConfigError
from stbtools.io.documents import (
    CROSS_VALIDATION_FILE,
    CrossValidation,
    EpochRecord,
    FoldScore,
    read_cross_validation,
    write_cross_validation,
)
from stbtools.pairs import load_pairs

app = typer_app("Train the learned completion method.")


@app.command()
@reports_errors
@cli_options(TrainConfig, NetConfig)
def train_command(
    datasets: list[Path] = typer.Argument(
        ..., metavar="DATASET... OUT", help="Folders of published-format .npz pairs, then the output folder."
    ),
    seed: int = typer.Option(0, help="Seed of the split, the augmentation and the initial weights."),
    val: Path = typer.Option(
        None,
        help="Folder of pairs to validate on, all of them, while all of DATASET trains "
        "(default: a split of DATASET by berry).",
    ),
    init_weights: Path = typer.Option(
        None,
        help="Start from this weights file (its network shape too) instead of a new network: "
        "fine-tuning, e.g. of the shipped weights (stbtools/data/weights/posenet.pt) on your own berries.",
    ),
    folds: int = typer.Option(
        0,
        metavar="K",
        help="Compare recipes instead of training one: berry-grouped K-fold cross-validation (5 is usual) "
        "of the recipe these options give against the shipped one at the same --epochs; writes "
        f"OUT/{CROSS_VALIDATION_FILE}. 0: train.",
    ),
    ensemble: int = typer.Option(
        0,
        metavar="K",
        help="Train an ensemble of K networks fine-tuned from --init-weights (required; its canonical shape "
        "frozen and shared), member k on all training berries but fold k of K with seed --seed+k, written as "
        "one weights file; sigma from their disagreement is calibrated on the validation berries no member "
        "saw (--uncertainty ensemble). 0: one network.",
    ),
    calibrate_folds: int = typer.Option(
        0,
        metavar="K",
        help="With --val-fraction 0 (a final model on every berry): calibrate its sigma cross-fitted, on the "
        "completions of K more networks trained alike, network k on all berries but fold k of K and scored on "
        f"fold k (in OUT/{CALIBRATION_FOLDS_DIR}/k; a stopped run goes on where it stopped). 0: no sigma.",
    ),
    seeds: int = typer.Option(1, min=1, help="With --folds: training seeds per fold (--seed, --seed+1, ...)."),
    extra: list[Path] = typer.Option(
        [],
        metavar="DIR",
        help="With --folds: a folder of pairs the compared recipe also trains on in every fold, never scored "
        "(exact-truth pairs of `synth partials`, for example); repeatable.",
    ),
    equal_steps: bool = typer.Option(
        False,
        "--equal-steps",
        help="With --folds: the compared recipe trains as many optimiser steps as the shipped one on each fold "
        "(with --extra pairs, fewer epochs), so that a difference is the pairs', not a longer training's.",
    ),
    shipped_from: Path = typer.Option(
        None,
        metavar="FILE",
        help=f"With --folds: the shipped recipe's scores from an earlier {CROSS_VALIDATION_FILE} of this "
        "version on the same DATASET, --folds, --seed and --epochs, instead of training its networks again "
        "(seeded: they would score the same); a file made on other folds or settings is refused.",
    ),
    *,
    configs: list,
) -> None:
    """Train the learned method on the CPU: weights of the best validation epoch (the last without
    validation), log and curve in OUT."""
    if len(datasets) < 2:
        raise ConfigError("give at least one dataset folder and then the output folder")
    *folders, out_dir = datasets
    config, net = configs
    if (extra or shipped_from or equal_steps) and not folds:
        raise ConfigError(
            "--extra, --equal-steps and --shipped-from belong to a recipe compared by --folds; to train on pairs,"
            " give them as DATASET"
        )
    if calibrate_folds:
        if folds or ensemble or val or init_weights or config.val_fraction != 0 or calibrate_folds < 2:
            raise ConfigError(
                "--calibrate-folds K (K >= 2) calibrates a final model of new networks on every berry: give"
                " --val-fraction 0 and no --folds, --ensemble, --val or --init-weights"
            )
        _train_cross_fitted(folders, Path(out_dir), calibrate_folds, config, net, seed)
        return
    if ensemble:
        if folds or ensemble < 2 or not init_weights:
            raise ConfigError(
                "--ensemble K needs K >= 2 and --init-weights (the members share its canonical shape), and no --folds"
            )
        _train_ensemble(folders, Path(out_dir), ensemble, init_weights, config, seed, val)
        return
    if folds:
        if val or init_weights:
            raise ConfigError("--folds cross-validates new networks on DATASET: it takes no --val or --init-weights")
        shipped = Recipe("shipped", TrainConfig(epochs=config.epochs, threads=config.threads), NetConfig())
        name = recipe_name(shipped, config, net, extra) + (" (equal steps)" if equal_steps else "")
        given = Recipe(name, config, net, load_pairs(extra) if extra else None, equal_steps)
        recipes = (
            [shipped]
            if (given.config, given.net, given.extra) == (shipped.config, shipped.net, None)
            else [shipped, given]
        )
        earlier = read_cross_validation(shipped_from) if shipped_from else None  # a bad file fails before any work
        with batch_progress("cross-validate") as advance:
            advance.expect(len(recipes) * folds * seeds)

            def on_network(name: str, score: FoldScore) -> None:
                advance.tick()
                # printed as it goes, so that a log file keeps the networks of a run that is stopped
                console.print(f"{name}: fold {score.fold}, seed {score.seed}: CD-L1 {score.cd_l1_mm:.3f} mm")

            report = cross_validate(
                load_pairs(folders), recipes, folds, range(seed, seed + seeds), seed, on_network, earlier
            )
        write_cross_validation(Path(out_dir) / CROSS_VALIDATION_FILE, report)
        _print_cross_validation(report, Path(out_dir))
        return
    pairs, validation = load_pairs(folders), load_pairs([val]) if val else None
    with batch_progress("train") as advance:
        advance.expect(config.epochs)

        def on_epoch(record: EpochRecord) -> None:
            advance.tick()
            if record.epoch % max(1, config.epochs // 10) == 0:  # printed as it goes, so that a log file shows progress
                val = "" if record.val_cd_l1_mm is None else f"validation {record.val_cd_l1_mm:.3f} mm, "
                console.print(
                    f"epoch {record.epoch}: train CD-L1 {record.train_cd_l1_mm:.3f} mm, {val}{record.seconds:.0f} s"
                )

        log = train(pairs, out_dir, config, net, seed, on_epoch, validation, init_weights)
    kept = (
        f"no validation: weights of the last epoch ({log.kept_epoch})"
        if log.best_val_cd_l1_mm is None
        else f"best validation CD-L1 {log.best_val_cd_l1_mm:.3f} mm (epoch {log.kept_epoch})"
    )
    out.print(
        f"{kept}; {len(log.left_out_mislabelled)} mislabelled pairs left out; weights, train-log.json"
        f"{', posenet.calibration.json (sigma)' if log.calibration else ''} and curve.png in {printable(out_dir)}"
    )


def _train_ensemble(
    folders: list[Path],
    out_dir: Path,
    members: int,
    init_weights: Path,
    config: TrainConfig,
    seed: int,
    val: Path | None,
) -> None:
    pairs, validation = load_pairs(folders), load_pairs([val]) if val else None
    with batch_progress("train ensemble") as advance:
        advance.expect(members * config.epochs)

        def on_epoch(member: int, record: EpochRecord) -> None:
            advance.tick()
            if record.epoch == config.epochs:
                console.print(f"member {member}: {record.epoch} epochs, {record.seconds:.0f} s")

        log = train_ensemble(pairs, out_dir, members, init_weights, config, seed, on_epoch, validation)
    out.print(
        f"ensemble of {members}: consensus CD-L1 {log.best_val_cd_l1_mm:.3f} mm on {log.val_pairs} validation pairs"
        f" no member saw; weights, train-log.json, posenet.calibration.json (sigma) in {printable(out_dir)}"
    )


def _train_cross_fitted(
    folders: list[Path], out_dir: Path, folds: int, config: TrainConfig, net: NetConfig, seed: int
) -> None:
    pairs = load_pairs(folders)
    with batch_progress("train") as advance:
        advance.expect(config.epochs * (folds + 1))

        def on_epoch(network: str, record: EpochRecord) -> None:
            advance.tick()
            if record.epoch % max(1, config.epochs // 10) == 0:
                console.print(f"{network}: epoch {record.epoch}: train CD-L1 {record.train_cd_l1_mm:.3f} mm")

        log = train_cross_fitted(pairs, out_dir, folds, config, net, seed, on_epoch)
    assert log.calibration is not None
    out.print(
        f"final model on {log.train_pairs} pairs, weights of the last epoch ({log.kept_epoch}); sigma calibrated on"
        f" {folds} folds' out-of-fold completions (scale {log.calibration.scale:.3f});"
        f" {len(log.left_out_mislabelled)} mislabelled pairs left out; weights, train-log.json,"
        f" posenet.calibration.json and curve.png in {printable(out_dir)}"
    )


def recipe_name(shipped: Recipe, config: TrainConfig, net: NetConfig, extra: list[Path]) -> str:
    """The compared recipe named by what it changes from the shipped one (``width=384 +synth``)."""
    changed = [
        f"{field}={value}"
        for ours, theirs in ((config, shipped.config), (net, shipped.net))
        for field, value in vars(ours).items()
        if value != getattr(theirs, field)
    ]
    return " ".join(changed + [f"+{folder.name}" for folder in extra]) or "shipped"


def _print_cross_validation(report: CrossValidation, out_dir: Path) -> None:
    from rich.table import Table

    def mm(value: float | None) -> str:
        return "" if value is None else f"{value:.3f}"

    table = Table(title=f"{report.folds}-fold cross-validation by berry, {len(report.seeds)} seed(s); mm")
    for column in ("recipe", "CD-L1", "sd folds", "sd seeds", "- shipped", "s.e.", "lower"):
        table.add_column(column, justify="left" if column == "recipe" else "right")
    for recipe in report.recipes:
        paired = recipe.against_shipped
        table.add_row(
            recipe.name,
            mm(recipe.mean_cd_l1_mm),
            mm(recipe.fold_std_mm),
            mm(recipe.seed_std_mm),
            "" if paired is None else f"{paired.mean_mm:+.3f}",
            "" if paired is None else mm(paired.standard_error_mm),
            "" if paired is None else f"{paired.lower}/{paired.networks}",
        )
    out.print(table)
    out.print(
        f"CD-L1 at the truth's size, last epoch of each network, on its held-out fold ({sum(report.fold_pairs)} "
        f"pairs of {sum(report.fold_berries)} berries; {len(report.left_out_mislabelled)} mislabelled left out); "
        f"{CROSS_VALIDATION_FILE} in {out_dir}"
    )
