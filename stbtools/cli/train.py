"""`stbtools train DATASET... OUT`: train the learned completion method."""

from __future__ import annotations

from pathlib import Path

import typer

from stbtools.cli.common import batch_progress, console, out, printable, reports_errors, typer_app
from stbtools.complete.learned import NetConfig
from stbtools.complete.train import TrainConfig, load_pairs, train
from stbtools.config import cli_options
from stbtools.errors import ConfigError
from stbtools.io.documents import EpochRecord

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
    *,
    configs: list,
) -> None:
    """Train the learned method on the CPU: weights of the best validation epoch, log and curve in OUT."""
    if len(datasets) < 2:
        raise ConfigError("give at least one dataset folder and then the output folder")
    *folders, out_dir = datasets
    config, net = configs
    pairs, validation = load_pairs(folders), load_pairs([val]) if val else None
    with batch_progress("train") as advance:
        advance.expect(config.epochs)

        def on_epoch(record: EpochRecord) -> None:
            advance.progress.update(advance.task, advance=1)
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
