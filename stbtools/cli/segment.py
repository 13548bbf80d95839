"""`stbtools segment FRAMES OUT`: per-berry clouds from masks and denoised depth."""

from __future__ import annotations

from pathlib import Path

import typer

from stbtools.batch import ExecutionConfig
from stbtools.cli.common import OutputOptions, reports_errors, run_stage, summarise, typer_app
from stbtools.config import cli_options
from stbtools.io.atomic import read_json
from stbtools.segment import SegmentConfig, segment_folder

app = typer_app("Per-berry clouds from masks and denoised depth.")


@app.command()
@reports_errors
@cli_options(SegmentConfig, ExecutionConfig, OutputOptions)
def segment(
    frames: Path = typer.Argument(
        ..., help="Frames folder (camera.json, rgb/, depth/, optional masks/), or a folder of masked scene clouds."
    ),
    out: Path = typer.Argument(..., help="Output folder: <frame>/instances.json and one PLY per berry."),
    *,
    configs: list,
) -> None:
    """Cut each berry's points out of the denoised frame with its mask, then remove outliers."""
    config, run, options = configs
    outcomes = run_stage("segment", segment_folder, frames, out, config, run, options)
    summarise(
        outcomes,
        out,
        "frames",
        berry_lines(out, outcomes),
        next_step=f"stbtools complete {out} COMPLETED (berries completed beside each frame), or stbtools run for every stage",
    )


def berry_lines(out: Path, outcomes) -> list[str]:
    """What the frames hold: berries kept by label, berries dropped, and the mask source."""
    kept = {"ripe": 0, "unripe": 0}
    dropped = 0
    for outcome in outcomes:
        if outcome.status != "failed":
            index = read_json(out / outcome.sample / "instances.json")
            for instance in index["instances"]:
                kept[instance["label"]] = kept.get(instance["label"], 0) + 1
            dropped += len(index["dropped"])
    masks = read_json(out / "manifest.json")["config"]["masks"]
    return [
        f"{kept['ripe']} ripe and {kept['unripe']} unripe berries kept, {dropped} detections dropped "
        f"(instances.json says why)",
        f"masks: {masks}",
    ]
