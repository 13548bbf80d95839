"""`stbtools annotate align|check`: automatic template labels and their review."""

from __future__ import annotations

from pathlib import Path

import typer

from stbtools.align import AlignConfig
from stbtools.annotate import CheckConfig, align_folder, check_folder, list_clouds
from stbtools.cli.common import batch_progress, out, reports_errors, summarise
from stbtools.config import cli_options

app = typer.Typer(help="Label partial berry clouds with the CAD template, and review labels.", no_args_is_help=True)


@app.command()
@reports_errors
@cli_options(AlignConfig)
def align(
    input: Path = typer.Argument(..., metavar="INPUT", help="A partial cloud, or a folder of them (PLY, PCD, XYZ, or published .npz)."),
    out_dir: Path = typer.Argument(..., metavar="OUT", help="Output folder: <stem>.json and <stem>.npz per sample."),
    template: Path = typer.Option(..., help="Template: points (.xyz, .ply, ...) or a mesh (.obj, .stl, ...), metres."),
    init: Path = typer.Option(None, help="Starting pose (4x4 JSON) or picked point pairs (JSON or CSV), or a folder "
                              "of <stem>.json/.csv; the pose is then refined instead of searched."),
    prior: str = typer.Option("none", help="'learned': pose as the published labellers would (the learned completion "
                              "completes the partial, the template is fitted to it) instead of the geometric search; "
                              "needs the learn extra."),
    seed: int = typer.Option(0, help="Seed of the hypothesis grid and subsamples."),
    overwrite: bool = typer.Option(False, help="Discard results made here with another config or other inputs."),
    *,
    configs: list,
) -> None:
    """Align the template to every partial cloud: global axis search, trimmed ICP, scores."""
    with batch_progress("align", len(list_clouds(input))) as advance:
        outcomes = align_folder(input, out_dir, template, configs[0], seed, init, overwrite, advance, prior)
    summarise(outcomes, out_dir, "alignments")


@app.command()
@reports_errors
@cli_options(CheckConfig)
def check(
    input: Path = typer.Argument(..., metavar="INPUT", help="A folder of .npz pairs (published, or `annotate align` output)."),
    out_dir: Path = typer.Argument(..., metavar="OUT", help="Output folder: qa.json, qa.html, renders/."),
    template: Path = typer.Option(None, help="Template, to check that transform_gt reproduces the ground truth."),
    overwrite: bool = typer.Option(False, help="Discard results made here with another config or other inputs."),
    *,
    configs: list,
) -> None:
    """Review labels: partial-to-ground-truth distances, free-space violations, stale transforms."""
    with batch_progress("check", len(list_clouds(input))) as advance:
        outcomes, records = check_folder(input, out_dir, configs[0], template, overwrite, advance)
    flagged = [r["sample"] for r in records if r["flagged"]]
    out.print(f"flagged {len(flagged)} of {len(records)} labels (review sheet: {out_dir / 'qa.html'})")
    summarise(outcomes, out_dir, "label reviews")
