"""`stbtools segment FRAMES OUT`: per-berry clouds from masks and denoised depth."""

from __future__ import annotations

from pathlib import Path

import typer

from stbtools.cli.common import batch_progress, reports_errors, summarise
from stbtools.colour_segment import ColourSegmentConfig
from stbtools.config import cli_options
from stbtools.denoise import DenoiseConfig
from stbtools.io.frames import CAMERA_FILE, list_frames
from stbtools.io.masks import parse_class_map
from stbtools.segment import SegmentConfig, cloud_files, segment_clouds, segment_frames
from stbtools.types import Ripeness


@reports_errors
@cli_options(DenoiseConfig, SegmentConfig, ColourSegmentConfig)
def segment(
    frames: Path = typer.Argument(
        ..., help="Frames folder (camera.json, rgb/, depth/, optional masks/), or a folder of masked scene clouds."
    ),
    out: Path = typer.Argument(..., help="Output folder: <frame>/instances.json and one PLY per berry."),
    masks: str = typer.Option(
        "auto",
        help="Detector masks: a COCO .json, or a folder of YOLO-seg labels, instance-id PNGs or one PNG "
        "per mask; 'colour' for the built-in colour segmenter; 'auto': FRAMES/masks if present, else colour.",
    ),
    class_map: str = typer.Option("", help="Class names to ripeness, e.g. 'red=ripe,0=unripe' (adds to the defaults)."),
    overlay: bool = typer.Option(False, help="Also write <frame>/overlay.png: the masks drawn over the frame."),
    label: Ripeness = typer.Option("ripe", help="Cloud input only: the ripeness given to every berry (clouds carry none)."),
    overwrite: bool = typer.Option(False, help="Discard results made here with another config or other inputs."),
    *,
    configs: list,
) -> None:
    """Cut each berry's points out of the denoised frame with its mask, then remove outliers."""
    denoise, config, colour = configs
    clouds = cloud_files(frames) if not (frames / CAMERA_FILE).exists() else []
    if clouds:
        with batch_progress("segment clouds", len(clouds)) as advance:
            outcomes = segment_clouds(frames, out, denoise, config, label, overwrite, advance)
        return summarise(outcomes, out, "clouds segmented")
    with batch_progress("segment", len(list_frames(frames))) as advance:
        outcomes = segment_frames(
            frames, out, denoise, config, None if masks == "auto" else masks,
            parse_class_map(class_map), colour, overlay, overwrite, advance,
        )  # fmt: skip
    summarise(outcomes, out, "frames segmented")
