"""`stbtools denoise FRAMES OUT`: depth frames to clean scene clouds."""

from __future__ import annotations

from pathlib import Path

import typer

from stbtools.batch import ExecutionConfig
from stbtools.cli.common import (
    JSON_OPTION,
    OutputOptions,
    reports_errors,
    run_stage,
    stage_options,
    summarise,
    typer_app,
)
from stbtools.denoise import DenoiseConfig, denoise_folder

app = typer_app("Depth frames to clean scene clouds.")


@app.command()
@reports_errors
@stage_options(DenoiseConfig, ExecutionConfig, OutputOptions)
def denoise(
    frames: Path = typer.Argument(..., help="Frames folder (camera.json, rgb/, depth/)."),
    out: Path = typer.Argument(..., help="Output folder: one coloured PLY per frame."),
    as_json: bool = JSON_OPTION,
    *,
    configs: list,
) -> None:
    """Median-blur depth, back-project it with the intrinsics and drop points in sparse voxels."""
    config, run, options = configs
    outcomes = run_stage("denoise", denoise_folder, frames, out, config, run, options)
    summarise(
        outcomes,
        out,
        "frames",
        next_step=f"stbtools segment {frames} {out}-segmented for per-berry clouds",
        as_json=as_json,
    )
