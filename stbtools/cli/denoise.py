"""`stbtools denoise FRAMES OUT`: depth frames to clean scene clouds."""

from __future__ import annotations

from pathlib import Path

import typer

from stbtools.cli.common import batch_progress, reports_errors, summarise
from stbtools.config import cli_options
from stbtools.denoise import DenoiseConfig, denoise_frames
from stbtools.io.frames import list_frames


@reports_errors
@cli_options(DenoiseConfig)
def denoise(
    frames: Path = typer.Argument(..., help="Frames folder (camera.json, rgb/, depth/)."),
    out: Path = typer.Argument(..., help="Output folder: one coloured PLY per frame."),
    overwrite: bool = typer.Option(False, help="Discard results made here with another config or other inputs."),
    *,
    configs: list,
) -> None:
    """Median-blur depth, back-project it with the intrinsics and drop points in sparse voxels."""
    with batch_progress("denoise", len(list_frames(frames))) as advance:
        outcomes = denoise_frames(frames, out, configs[0], overwrite, advance)
    summarise(outcomes, out, "scene clouds")
