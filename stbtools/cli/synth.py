"""`stbtools synth ...`: synthetic scenes and datasets, extra occlusion, realism statistics."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import typer
from rich.table import Table

from stbtools.cad import ShapeRanges
from stbtools.cli.common import batch_progress, out, reports_errors, summarise
from stbtools.config import cli_options
from stbtools.errors import InputError
from stbtools.synth.dataset import STAT_NAMES, DatasetConfig, pair_statistics, synth_scenes
from stbtools.synth.occlude import input_files, occlude_files, parse_coverages
from stbtools.synth.scene import SceneConfig
from stbtools.synth.sensor import SensorConfig

app = typer.Typer(help="Synthetic RGB-D scenes of strawberry plants seen by a simulated D435i.", no_args_is_help=True)


@app.command()
@reports_errors
@cli_options(SceneConfig, ShapeRanges, SensorConfig, DatasetConfig)
def scenes(
    out_dir: Path = typer.Argument(..., metavar="OUT", help="Output folder (frames/, pairs/, scenes/, truth/, coco.json, dataset.json)."),
    count: int = typer.Option(10, help="Scenes to generate."),
    seed: int = typer.Option(0, help="Dataset seed; the same seed gives the same bytes."),
    overwrite: bool = typer.Option(False, help="Discard results made here with another config."),
    *,
    configs: list,
) -> None:
    """Sample, render and sense scenes; write frames, masks, per-berry truth, pairs and USD stages."""
    scene, shapes, sensor, dataset = configs
    with batch_progress("synth scenes", count) as advance:
        outcomes = synth_scenes(out_dir, count, seed, scene, shapes, sensor, dataset, overwrite, advance)
    summarise(outcomes, out_dir, "scenes")


@app.command()
@reports_errors
def occlude(
    source: Path = typer.Argument(..., metavar="INPUT", help="A published-format .npz pair or .ply partial, or a folder of them."),
    out_dir: Path = typer.Argument(..., metavar="OUT", help="Output folder: coverage_<share>/<file> per coverage."),
    coverage: str = typer.Option("0.1,0.2,0.3,0.4", help="Shares of each partial's points to hide, comma-separated."),
    seed: int = typer.Option(0, help="Seed of the occluders."),
    overwrite: bool = typer.Option(False, help="Discard results made here with other settings."),
) -> None:
    """Hide a view-consistent region of each partial cloud (the ground truth is kept as it is)."""
    coverages = parse_coverages(coverage)
    with batch_progress("synth occlude", len(input_files(source))) as advance:
        outcomes = occlude_files(source, out_dir, coverages, seed, overwrite, advance)
    summarise(outcomes, out_dir, "partials occluded")


def _pairs(folder: Path) -> list[Path]:
    files = sorted(folder.rglob("*.npz")) if folder.is_dir() else []
    if not files:
        raise InputError("no .npz completion pairs here", folder)
    return files


@app.command()
@reports_errors
def stats(
    synthetic: Path = typer.Argument(..., help="Folder of synthetic pairs (e.g. OUT/pairs), searched recursively."),
    real: Path = typer.Option(None, help="Folder of real pairs to compare with (e.g. seed-data/test)."),
) -> None:
    """Statistics of partial clouds (points, visible fraction, extent, CD-L1 to the ground truth, roughness),
    synthetic beside real: 10th, 50th and 90th percentiles."""
    columns = {"synthetic": pair_statistics(_pairs(synthetic))}
    if real is not None:
        columns["real"] = pair_statistics(_pairs(real))
    table = Table(title="Partial clouds: p10 / median / p90")
    table.add_column("statistic")
    for name, stats_ in columns.items():
        table.add_column(f"{name} ({len(next(iter(stats_.values())))} pairs)", justify="right")
    for key, text in STAT_NAMES.items():
        table.add_row(text, *(" / ".join(f"{v:.3g}" for v in np.percentile(s[key], [10, 50, 90])) for s in columns.values()))
    out.print(table)
