"""`stbtools run FRAMES OUT`: denoise, segment, complete and plan, configured by one TOML file."""

from __future__ import annotations

from pathlib import Path

import typer

from stbtools.batch import ExecutionConfig, execution
from stbtools.cli.common import batch_progress, out, reports_errors
from stbtools.config import cli_options
from stbtools.io.frames import list_frames
from stbtools.pipeline import config_toml, read_config, run_pipeline


def _print_config(value: bool) -> None:
    if value:
        print(config_toml(), end="")
        raise typer.Exit()


@reports_errors
@cli_options(ExecutionConfig)
def run(
    frames: Path = typer.Argument(..., help="A frames folder (camera.json, rgb/, depth/, optional masks/)."),
    out_dir: Path = typer.Argument(..., metavar="OUT", help="Output folder: denoised/, segmented/, completed/, plans/, summary.json."),
    config: Path = typer.Option(None, "--config", help="TOML file with [run], [denoise], [segment], [colour] and "
                                "[plan] tables; missing keys take the published defaults (see --print-config)."),
    print_config: bool = typer.Option(False, "--print-config", callback=_print_config, is_eager=True,
                                      help="Print the default config, every field documented, and exit."),
    overwrite: bool = typer.Option(False, help="Discard results made here with another config or other inputs."),
    *,
    configs: list,
) -> None:
    """The whole method on captured frames: denoise, segment, complete every berry, plan a grasp."""
    pipeline_config = read_config(config)
    count = len(list_frames(frames))
    with execution(configs[0]), batch_progress("run", 4 * count) as advance:
        summary = run_pipeline(frames, out_dir, pipeline_config, overwrite, advance)
    out.print(f"{len(summary['per_frame'])} frames, {summary['planned']} with a grasp trajectory "
              f"(completion: {summary['method']}); results in {out_dir}/")  # fmt: skip
    for failure in summary["failed"]:
        out.print(f"[red]failed[/]: {failure['sample']}: {failure['message']}")
    if summary["failed"]:
        raise typer.Exit(1)
