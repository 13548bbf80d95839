"""`stbtools segment FRAMES OUT`: per-berry clouds from masks and denoised depth."""

from __future__ import annotations

import re
from collections import Counter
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
from stbtools.io.documents import INSTANCES_FILE, read_instances
from stbtools.io.manifest import MANIFEST, read_manifest
from stbtools.segment import SegmentConfig, segment_folder

app = typer_app("Per-berry clouds from masks and denoised depth.")


@app.command()
@reports_errors
@stage_options(SegmentConfig, ExecutionConfig, OutputOptions)
def segment(
    frames: Path = typer.Argument(
        ..., help="Frames folder (camera.json, rgb/, depth/, optional masks/), or a folder of masked scene clouds."
    ),
    out: Path = typer.Argument(..., help="Output folder: <frame>/instances.json and one PLY per berry."),
    as_json: bool = JSON_OPTION,
    *,
    configs: list,
) -> None:
    """Cut each berry's points out of the denoised frame with its mask, then remove outliers."""
    config, run, options = configs
    outcomes = run_stage("segment", segment_folder, frames, out, config, run, options)
    depth = read_manifest(out / MANIFEST).config.get("depth", True)
    summarise(
        outcomes,
        out,
        "frames",
        berry_lines(out, outcomes),
        next_step=(
            f"stbtools complete {out} {out}-completed (berries completed beside each frame)"
            if depth
            else f"open the overlay.png of each image in {out}; masks.png holds the instance ids (no depth, so no clouds)"
        ),
        as_json=as_json,
    )


def berry_lines(out: Path, outcomes) -> list[str]:
    """What the frames hold: berries kept by label, frames without a berry, the detections dropped
    by reason, and the mask source."""
    kept: Counter[str] = Counter()
    dropped: list[str] = []
    empty = 0
    for outcome in outcomes:
        if outcome.status != "failed":
            index = read_instances(out / outcome.sample / INSTANCES_FILE)
            kept.update(instance.label for instance in index.instances)
            empty += not index.instances
            dropped += [d.reason for d in index.dropped]
    config = read_manifest(out / MANIFEST).config
    lines = [
        f"{kept['ripe']} ripe and {kept['unripe']} unripe berries kept"
        + (f"; {empty} frame{'s' if empty != 1 else ''} without a berry" if empty else ""),
        f"masks: {config['masks']}" + ("" if config.get("depth", True) else "; no depth: 2-D masks only"),
    ]
    if dropped:
        lines.append(f"{len(dropped)} detections dropped ({INSTANCES_FILE} says why):")
        lines += [f"  {count} x {reason}" for count, reason in reason_kinds(dropped)]
    return lines


NUMBER = re.compile(r"\d+(?:\.\d+)?")


def reason_kinds(reasons: list[str]) -> list[tuple[int, str]]:
    """Reasons of one kind (the same words, other numbers: "score 0.31 below 0.5", "score 0.2 below
    0.5") counted as one, each number that varies shown as its range ("score 0.2 to 0.31 below
    0.5"); the most frequent first."""
    kinds: dict[str, list[list[str]]] = {}
    for reason in reasons:
        kinds.setdefault(NUMBER.sub("\0", reason), []).append(NUMBER.findall(reason))
    shown = []
    for words, numbers in kinds.items():
        ranges = []
        for values in zip(*numbers):
            low, high = min(values, key=float), max(values, key=float)
            ranges.append(low if float(low) == float(high) else f"{low} to {high}")
        parts = words.split("\0")
        text = parts[0] + "".join(r + p for r, p in zip(ranges, parts[1:]))
        shown.append((len(numbers), text))
    return sorted(shown, key=lambda kind: -kind[0])
