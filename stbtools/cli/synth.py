"""`stbtools synth scenes|clusters|partials|occlude|stats`: synthetic data seen by a simulated D435i."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import typer
from rich.table import Table

from stbtools.batch import ExecutionConfig
from stbtools.cli.common import (
    JSON_OPTION,
    OutputOptions,
    out,
    reports_errors,
    run_stage,
    stage_options,
    summarise,
    typer_app,
)
from stbtools.dataset import pair_files
from stbtools.pairs import STAT_NAMES, pair_statistics
from stbtools.synth.dataset import SynthConfig, synthesize_folder
from stbtools.synth.ellipsoid_scenes import ClustersConfig, clusters_folder
from stbtools.synth.occlude import OccludeConfig, occlude_folder
from stbtools.synth.partials import PartialsConfig, partials_folder

app = typer_app("Synthetic RGB-D scenes of strawberry plants seen by a simulated D435i.")


@app.command()
@reports_errors
@stage_options(SynthConfig, ExecutionConfig, OutputOptions)
def scenes(
    out_dir: Path = typer.Argument(
        ..., metavar="OUT", help="Output folder (frames/, pairs/, scenes/, truth/, coco.json, dataset.json)."
    ),
    as_json: bool = JSON_OPTION,
    *,
    configs: list,
) -> None:
    """Sample, render and sense scenes; write frames, masks, per-berry truth, pairs and USD stages."""
    config, run, options = configs
    result = run_stage("synth scenes", synthesize_folder, None, out_dir, config, run, options)
    counts = result.summary.counts
    summarise(
        result.outcomes,
        out_dir,
        "scenes",
        [
            f"{counts['berries']} berries ({counts['ripe']} ripe, {counts['unripe']} unripe), {counts['visible_berries']} visible",
            f"{counts['pairs']} pairs: {counts['pairs_train']} train, {counts['pairs_val']} val, {counts['pairs_test']} test",
        ],
        as_json=as_json,
    )


@app.command()
@reports_errors
@stage_options(ClustersConfig, ExecutionConfig, OutputOptions)
def clusters(
    out_dir: Path = typer.Argument(
        ..., metavar="OUT", help="Output folder: <scene>/truth.json, scene.json and partial/<id>.ply."
    ),
    as_json: bool = JSON_OPTION,
    *,
    configs: list,
) -> None:
    """Dense clusters of ellipsoid berries with their exact geometry (the grasp evaluation's scenes)."""
    config, run, options = configs
    outcomes = run_stage("synth clusters", clusters_folder, None, out_dir, config, run, options)
    summarise(outcomes, out_dir, "scenes", as_json=as_json)


@app.command()
@reports_errors
@stage_options(PartialsConfig, ExecutionConfig, OutputOptions)
def partials(
    out_dir: Path = typer.Argument(..., metavar="OUT", help="Output folder: partial_<k>.npz pairs."),
    as_json: bool = JSON_OPTION,
    *,
    configs: list,
) -> None:
    """Exact-truth completion pairs: a template at known poses seen by the simulated D435i behind a leaf."""
    config, run, options = configs
    outcomes = run_stage("synth partials", partials_folder, None, out_dir, config, run, options)
    summarise(outcomes, out_dir, "pairs", next_step=f"stbtools complete {out_dir} {out_dir}-completed", as_json=as_json)


@app.command()
@reports_errors
@stage_options(OccludeConfig, ExecutionConfig, OutputOptions)
def occlude(
    source: Path = typer.Argument(
        ..., metavar="INPUT", help="A published-format .npz pair or .ply partial, or a folder of them."
    ),
    out_dir: Path = typer.Argument(..., metavar="OUT", help="Output folder: coverage_<share>/<file> per coverage."),
    as_json: bool = JSON_OPTION,
    *,
    configs: list,
) -> None:
    """Hide a view-consistent region of each partial cloud (the ground truth is kept as it is)."""
    config, run, options = configs
    outcomes = run_stage("synth occlude", occlude_folder, source, out_dir, config, run, options)
    summarise(outcomes, out_dir, "partials", as_json=as_json)


@app.command()
@reports_errors
def stats(
    synthetic: Path = typer.Argument(..., help="Folder of synthetic pairs (e.g. OUT/pairs), searched recursively."),
    real: Path = typer.Option(None, help="Folder of real pairs to compare with (e.g. seed-data/test)."),
) -> None:
    """Statistics of partial clouds (points, visible fraction, extent, CD-L1 to the ground truth,
    roughness), synthetic beside real: 10th, 50th and 90th percentiles."""
    columns = {"synthetic": pair_statistics(pair_files(synthetic))}
    if real is not None:
        columns["real"] = pair_statistics(pair_files(real))
    table = Table(title="Partial clouds: p10 / median / p90")
    table.add_column("statistic")
    for name, values in columns.items():
        table.add_column(f"{name} ({len(next(iter(values.values())))} pairs)", justify="right")
    for key, text in STAT_NAMES.items():
        table.add_row(
            text, *(" / ".join(f"{v:.3g}" for v in np.percentile(s[key], [10, 50, 90])) for s in columns.values())
        )
    out.print(table)
