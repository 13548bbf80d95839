"""`stbtools complete INPUT OUT`: complete partial berry clouds."""

from __future__ import annotations

from pathlib import Path

import typer

from stbtools.batch import ExecutionConfig
from stbtools.cli.common import (
    JSON_OPTION,
    OutputOptions,
    print_json,
    reports_errors,
    run_stage,
    stage_options,
    summarise,
    typer_app,
)
from stbtools.complete import CompleteConfig
from stbtools.complete.run import complete_folder
from stbtools.io.documents import METRICS_FILE, as_json_value
from stbtools.io.manifest import MANIFEST, read_manifest

app = typer_app("Complete partial berry clouds.")


@app.command()
@reports_errors
@stage_options(CompleteConfig, ExecutionConfig, OutputOptions, omit=())  # learned runs torch
def complete(
    input_dir: Path = typer.Argument(
        ...,
        metavar="INPUT",
        help="Partial clouds (published-format .npz pairs, PLY, "
        "PCD, XYZ), one file or a folder of them, or a segment output folder.",
    ),
    out_dir: Path = typer.Argument(
        ...,
        metavar="OUT",
        help="Output folder: <stem>.ply per partial and metrics.json, "
        "or <frame>/scene.json per frame of a segment output.",
    ),
    as_json: bool = JSON_OPTION,
    *,
    configs: list,
) -> None:
    """Complete every partial berry cloud; score it where the ground truth is known."""
    config, run, options = configs
    result = run_stage(f"complete ({config.method})", complete_folder, input_dir, out_dir, config, run, options)
    outcomes, metrics = result.outcomes, result.summary
    lines = []
    if metrics is not None:
        summary = metrics.summary
        sized = summary.get("cd_l1_fps_mm")  # absent where samples kept from an earlier release lack it
        lines.append(
            f"CD-L1 mean {summary['cd_l1_mm'].mean:.3f} mm, median {summary['cd_l1_mm'].median:.3f} mm"
            + (f"; at the ground truth's size (as published) {sized.mean:.3f} mm" if sized else "")
        )
        lines.append(
            f"F-score at 1 mm {summary['fscore_1mm'].mean:.3f}, at 2 mm {summary['fscore_2mm'].mean:.3f} "
            f"({out_dir / METRICS_FILE})"
        )
        if uncertainty := metrics.uncertainty:
            shares = "/".join(f"{100 * uncertainty[f'coverage_{q}']:.0f}" for q in (50, 80, 95))
            rho = uncertainty.get("spearman_sigma_cd_l1")
            lines.append(
                f"uncertainty ({config.uncertainty_method()}): points within the 50/80/95 % bounds {shares} %"
                + (f"; Spearman of sigma and CD-L1 across berries {rho:.2f}" if rho is not None else "")
            )
    if as_json:
        print_json({"outcomes": as_json_value(outcomes), "metrics": as_json_value(metrics)})
    summarise(outcomes, out_dir, "partials", lines, next_step=_next_step(input_dir, out_dir, outcomes), quiet=as_json)


def _next_step(input_dir: Path, out_dir: Path, outcomes) -> str:
    """A command that draws what was completed: a frame's berries for a segment output (each
    frame is a folder of its own), the partials with their completions otherwise."""
    if not (input_dir / MANIFEST).is_file() or read_manifest(input_dir / MANIFEST).stage != "segment":
        return f"stbtools view {input_dir} {out_dir}-pictures --completed {out_dir} to see the errors, stbtools report {out_dir} {out_dir}-report"
    frame = next((o.sample for o in outcomes if o.status != "failed"), None)
    if frame is None:
        return f"stbtools report {out_dir} {out_dir}-report"
    return f"stbtools view {input_dir / frame} {out_dir}-pictures/{frame} --completed {out_dir / frame} to see the berries of frame {frame}"
