"""`stbtools complete INPUT OUT --method M` and `stbtools complete train DATASET... OUT`."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from stbtools.cli.common import DefaultCommandGroup, batch_progress, console, out, reports_errors, summarise
from stbtools.complete import METHODS
from stbtools.complete.learned import NetConfig
from stbtools.complete.run import INPUT_SUFFIXES, METRICS, complete_folder
from stbtools.complete.train import TrainConfig, load_pairs, train
from stbtools.config import cli_options

app = typer.Typer(cls=DefaultCommandGroup, no_args_is_help=True, help="Complete partial berry clouds, or train the learned method.")


@app.command("run")
@reports_errors
def complete(
    input_dir: Path = typer.Argument(..., metavar="INPUT", help="Folder of partials: published-format .npz or PLY."),
    out_dir: Path = typer.Argument(..., metavar="OUT", help="Output folder: <stem>.ply per sample, metrics.json."),
    method: str = typer.Option(next(iter(METHODS)), help=f"Completion method: {', '.join(METHODS)}."),
    gt: Path = typer.Option(None, help="Folder of ground truth <stem>.ply or .npz, for PLY partials."),
    template: Path = typer.Option(None, help="Template mesh or point set for --method template (default: cad/strawberry_default.ply)."),
    weights: Path = typer.Option(None, help="Weights file for --method learned (default: the shipped weights)."),
    overwrite: bool = typer.Option(False, help="Discard results made here with another config or other inputs."),
) -> None:
    """Complete every partial berry cloud (the default command); score it where ground truth is known."""
    count = sum(p.suffix.lower() in INPUT_SUFFIXES for p in input_dir.iterdir()) if input_dir.is_dir() else 0
    with batch_progress(f"complete ({method})", count) as advance:
        options = {k: v for k, v in (("template", template), ("weights", weights)) if v is not None}
        outcomes = complete_folder(input_dir, out_dir, method, gt, overwrite, advance, options)
    metrics = out_dir / METRICS
    if metrics.exists():
        summary = json.loads(metrics.read_text())["summary"]
        published = summary.get("cd_l1_fps_mm")  # absent where samples kept from an earlier release lack it
        out.print(
            f"CD-L1 mean {summary['cd_l1_mm']['mean']:.3f} mm, median {summary['cd_l1_mm']['median']:.3f} mm; "
            + (f"at the ground truth's size (as published) {published['mean']:.3f} mm; " if published else "")
            + f"F@1mm {summary['fscore_1mm']['mean']:.3f}, F@2mm {summary['fscore_2mm']['mean']:.3f} ({metrics})"
        )
    summarise(outcomes, out_dir, "completed berries")


@app.command("train")
@reports_errors
@cli_options(TrainConfig, NetConfig)
def train_command(
    datasets: list[Path] = typer.Argument(..., metavar="DATASET... OUT", help="Folders of published-format .npz pairs, then the output folder."),
    seed: int = typer.Option(0, help="Seed of the split, the augmentation and the initial weights."),
    val: Path = typer.Option(None, help="Folder of pairs to validate on, all of them, while all of DATASET trains "
                             "(default: a split of DATASET by berry). Choosing on the pairs you report flatters them."),
    *,
    configs: list,
) -> None:
    """Train the learned method on the CPU: weights of the best validation epoch, log and curve in OUT."""
    if len(datasets) < 2:
        raise typer.BadParameter("give at least one dataset folder and the output folder")
    *folders, out_dir = datasets
    config, net = configs
    pairs, validation = load_pairs(folders), load_pairs([val]) if val else None
    with batch_progress("train", config.epochs) as advance:
        def on_epoch(record: dict) -> None:
            advance(None)
            if record["epoch"] % max(1, config.epochs // 10) == 0:  # printed as it goes, so that a log file shows progress
                val = "" if record["val_cd_l1_mm"] is None else f"validation {record['val_cd_l1_mm']:.3f} mm, "
                console.print(f"epoch {record['epoch']}: train CD-L1 {record['train_cd_l1_mm']:.3f} mm, {val}"
                              f"{record['seconds']:.0f} s")  # fmt: skip

        log = train(pairs, out_dir, config, net, seed, on_epoch, validation)
    kept = (f"no validation: weights of the last epoch ({log['kept_epoch']})" if log["best_val_cd_l1_mm"] is None else
            f"best validation CD-L1 {log['best_val_cd_l1_mm']:.3f} mm (epoch {log['kept_epoch']})")  # fmt: skip
    out.print(f"{kept}; {len(log['left_out_mislabelled'])} mislabelled pairs left out; weights, train-log.json and "
              f"curve.png in {out_dir}")  # fmt: skip
