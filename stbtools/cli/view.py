"""`stbtools view INPUT OUT`: pictures of partials, completions and their truth."""

from __future__ import annotations

from pathlib import Path

import typer

from stbtools.batch import ExecutionConfig
from stbtools.cli.common import (
    JSON_OPTION,
    LOCAL,
    OutputOptions,
    reports_errors,
    run_stage,
    stage_options,
    summarise,
    typer_app,
)
from stbtools.report.view import ViewConfig, view_folder

app = typer_app("Pictures of partials, completions and their truth.")


@app.command()
@reports_errors
@stage_options(ViewConfig, ExecutionConfig, OutputOptions, omit=LOCAL)  # quick drawings: local workers
def view(
    input: Path = typer.Argument(
        ..., metavar="INPUT", help="A partial cloud or published-format pair, or a folder of them."
    ),
    out: Path = typer.Argument(..., metavar="OUT", help="Output folder: <stem>.png per partial."),
    as_json: bool = JSON_OPTION,
    *,
    configs: list,
) -> None:
    """Draw each partial (red), its ground truth (grey) and its completion coloured by the distance
    to the truth (colour bar in mm), from the camera, the side and above."""
    config, run, options = configs
    outcomes = run_stage("view", view_folder, input, out, config, run, options)
    summarise(outcomes, out, "pictures", next_step=f"open {out / 'index.html'}", as_json=as_json)
