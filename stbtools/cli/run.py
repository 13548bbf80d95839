"""`stbtools run FRAMES OUT`: denoise, segment, complete and plan, configured by one TOML file."""

from __future__ import annotations

from pathlib import Path

import typer

from stbtools.batch import ExecutionConfig
from stbtools.cli.common import OutputOptions, reports_errors, run_stage, summarise, typer_app
from stbtools.config import cli_options
from stbtools.pipeline import config_toml, read_config, run_folder

app = typer_app("The whole method on captured frames.")


def _print_config(value: bool) -> None:
    if value:
        print(config_toml(), end="")
        raise typer.Exit()


@app.command()
@reports_errors
@cli_options(ExecutionConfig, OutputOptions)
def run(
    frames: Path = typer.Argument(..., help="A frames folder (camera.json, rgb/, depth/, optional masks/)."),
    out_dir: Path = typer.Argument(
        ..., metavar="OUT", help="Output folder: segmented/, completed/, plans/, summary.json."
    ),
    config: Path = typer.Option(
        None,
        "--config",
        help="TOML file with [segment] (and [segment.denoise], "
        "[segment.colour]), [complete] and [plan] tables; missing keys take the published "
        "defaults (see --print-config).",
    ),
    print_config: bool = typer.Option(
        False,
        "--print-config",
        callback=_print_config,
        is_eager=True,
        help="Print the default config, every field documented, and exit.",
    ),
    *,
    configs: list,
) -> None:
    """The whole method on captured frames: denoise, segment, complete every berry, plan a grasp."""
    execution, options = configs
    pipeline = read_config(config)
    result = run_stage("run", run_folder, frames, out_dir, pipeline, execution, options)
    summary = result.summary
    summarise(
        result.outcomes,
        out_dir,
        "samples",
        [
            f"{len(summary.per_frame)} frames, {summary.planned} with a grasp trajectory",
            f"masks: {summary.masks}; completion: {summary.method}",
        ],
        next_step=f"stbtools report {out_dir} REPORT, or stbtools view on {out_dir}/<frame>/ to see the berries",
    )
