"""`stbtools capture ...`: recordings, datasets and image sets to frames folders, clouds and models."""

from __future__ import annotations

from pathlib import Path

import typer

from stbtools import capture
from stbtools.batch import Outcome
from stbtools.capture import CaptureConfig
from stbtools.capture.colmap import (
    ModelSummary,
    SfmConfig,
    convert_model,
    image_files,
    run_sfm,
)
from stbtools.cli.common import (
    batch_progress,
    console,
    error_line,
    out,
    reports_errors,
    summarise,
)
from stbtools.config import cli_options

app = typer.Typer(
    help="Capture conversion: RGB-D recordings, TUM, ROS bags, Isaac Sim output and image sets to frames folders.",
    no_args_is_help=True,
)
_OVERWRITE = typer.Option(False, help="Discard results made here with another config or other inputs.")


@app.command()
@reports_errors
@cli_options(CaptureConfig)
def convert(
    src: Path = typer.Argument(..., help="Source: a folder of pairs, a TUM sequence, a .bag/.db3 recording, a ROS bag, Isaac Sim output."),
    out_dir: Path = typer.Argument(..., metavar="OUT", help="Output frames folder (camera.json, rgb/, depth/, frames.json)."),
    overwrite: bool = _OVERWRITE,
    *,
    configs: list,
) -> None:
    """Write a frames folder (and with --clouds one coloured PLY per frame) from a capture source."""
    config: CaptureConfig = configs[0]
    source = capture.open_source(src, config)
    out.print(f"{src}: {source.description} -> format {source.format}", soft_wrap=True)
    for note in source.notes:
        out.print(f"  {note}", soft_wrap=True)
    with batch_progress(f"convert {source.format}", source.count) as advance:
        result = capture.convert(source, out_dir, config, overwrite, advance)
    if result.stopped:
        error_line(f"{src}: stopped after writing {result.written} frames: {result.stopped} "
                   f"(the frames written are complete; {capture.FRAMES_INDEX} lists them)")  # fmt: skip
    summarise(result.outcomes, out_dir, "frames")
    if result.stopped:
        raise typer.Exit(1)


@app.command()
@reports_errors
@cli_options(SfmConfig)
def sfm(
    images: Path = typer.Argument(..., help="Folder of overlapping images of a static scene."),
    out_dir: Path = typer.Argument(..., metavar="OUT", help="Output: points.ply, cameras.json, poses.json, summary.json, sparse/."),
    overwrite: bool = _OVERWRITE,
    *,
    configs: list,
) -> None:
    """Structure from motion with pycolmap: features, matching, incremental mapping (CPU)."""
    total = len(image_files(images))
    with batch_progress("register images", total) as advance:
        summary = run_sfm(images, out_dir, configs[0], overwrite,
                          on_stage=lambda stage: console.print(f"  {stage} ..."),
                          on_image=lambda: advance(Outcome("image", "done")))  # fmt: skip
    _print_model(summary, out_dir)


@app.command()
@reports_errors
def colmap(
    model: Path = typer.Argument(..., help="COLMAP model folder: cameras, images, points3D as .bin or .txt."),
    out_dir: Path = typer.Argument(..., metavar="OUT", help="Output: points.ply, cameras.json, poses.json, summary.json, sparse/."),
    overwrite: bool = _OVERWRITE,
) -> None:
    """Convert an existing COLMAP model (binary or text) to a sparse cloud, cameras and poses."""
    _print_model(convert_model(model, out_dir, overwrite), out_dir)


def _print_model(summary: ModelSummary, out_dir: Path) -> None:
    out.print(f"registered {summary.registered} of {summary.images} images, {summary.points} points, "
              f"mean reprojection error {summary.mean_reprojection_error_px:.3f} px -> {out_dir}", soft_wrap=True)  # fmt: skip
    for warning in summary.warnings:
        out.print(f"  warning: {warning}", soft_wrap=True)
