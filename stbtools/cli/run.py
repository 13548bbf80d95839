"""`stbtools run FRAMES OUT`: denoise, segment, complete and plan, configured by one TOML file."""

from __future__ import annotations

from pathlib import Path

import typer

from stbtools.batch import ExecutionConfig, Outcome
from stbtools.cli.common import (
    JSON_OPTION,
    SET_OPTION,
    OutputOptions,
    closed_pipe,
    counted,
    print_json,
    reports_errors,
    run_stage,
    stage_options,
    summarise,
    typer_app,
    with_settings,
)
from stbtools.io.documents import as_json_value
from stbtools.pipeline import config_toml, read_config, run_folder

app = typer_app("The whole method on captured frames.")


def _print_config(value: bool) -> None:
    if value:
        try:
            print(config_toml(), end="", flush=True)
        except BrokenPipeError:  # an eager option runs before reports_errors
            closed_pipe()
        raise typer.Exit()


@app.command()
@reports_errors
@stage_options(ExecutionConfig, OutputOptions, omit=())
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
        rich_help_panel="Input",
    ),
    settings: list[str] = SET_OPTION,
    print_config: bool = typer.Option(
        False,
        "--print-config",
        callback=_print_config,
        is_eager=True,
        help="Print the default config, every field documented, and exit.",
    ),
    as_json: bool = JSON_OPTION,
    *,
    configs: list,
) -> None:
    """The whole method on captured frames: denoise, segment, complete every berry, plan a grasp."""
    execution, options = configs
    pipeline = with_settings(read_config(config), settings)
    result = run_stage("run", run_folder, frames, out_dir, pipeline, execution, options)
    summary = result.summary
    if as_json:
        print_json(as_json_value(summary))
    hint = f"stbtools report {out_dir} {out_dir}-report"
    if summary.per_frame:
        frame = summary.per_frame[0].frame
        hint += (
            f", or stbtools view {out_dir}/segmented/{frame} {out_dir}-pictures/{frame} "
            f"--completed {out_dir}/completed/{frame} to see the berries of frame {frame}"
        )
    summarise(
        per_frame(result.outcomes),
        out_dir,
        "frames",
        [
            f"{summary.planned} of {counted(len(summary.per_frame), 'frame')} with a grasp trajectory",
            f"masks: {summary.masks}; completion: {summary.method}",
        ],
        next_step=hint,
        quiet=as_json,
    )


def per_frame(outcomes: list[Outcome]) -> list[Outcome]:
    """One outcome per frame from those of its stages (segment, complete, plan): failed with the
    first stage's reason if one failed, else done if one ran, else resumed."""
    stages: dict[str, list[Outcome]] = {}
    for outcome in outcomes:
        stages.setdefault(outcome.sample, []).append(outcome)
    frames = []
    for frame, steps in stages.items():
        failed = next((o for o in steps if o.status == "failed"), None)
        status = "done" if any(o.status == "done" for o in steps) else "skipped"
        frames.append(failed or Outcome(frame, status))
    return frames
