"""`stbtools segment FRAMES OUT`: per-berry clouds from masks and denoised depth."""

from __future__ import annotations

from pathlib import Path

import typer

from stbtools.cli.common import batch_progress, reports_errors, summarise
from stbtools.colour_segment import ColourSegmentConfig
from stbtools.config import cli_options
from stbtools.denoise import DenoiseConfig
from stbtools.io.frames import list_frames
from stbtools.io.masks import parse_class_map
from stbtools.segment import SegmentConfig, segment_frames


@reports_errors
@cli_options(DenoiseConfig, SegmentConfig, ColourSegmentConfig)
def segment(
    frames: Path = typer.Argument(..., help="Frames folder (camera.json, rgb/, depth/, optional masks/)."),
    out: Path = typer.Argument(..., help="Output folder: <frame>/instances.json and one PLY per berry."),
    masks: str = typer.Option(
        "auto",
        help="Detector masks: a COCO .json, or a folder of YOLO-seg labels, instance-id PNGs or one PNG "
        "per mask; 'colour' for the built-in colour segmenter; 'auto': FRAMES/masks if present, else colour.",
    ),
    class_map: str = typer.Option("", help="Class names to ripeness, e.g. 'red=ripe,0=unripe' (adds to the defaults)."),
    overlay: bool = typer.Option(False, help="Also write <frame>/overlay.png: the masks drawn over the frame."),
    overwrite: bool = typer.Option(False, help="Discard results made here with another config or other inputs."),
    *,
    configs: list,
) -> None:
    """Cut each berry's points out of the denoised frame with its mask, then remove outliers."""
    denoise, config, colour = configs
    with batch_progress("segment", len(list_frames(frames))) as advance:
        outcomes = segment_frames(
            frames, out, denoise, config, None if masks == "auto" else masks,
            parse_class_map(class_map), colour, overlay, overwrite, advance,
        )  # fmt: skip
    summarise(outcomes, out, "frames segmented")
