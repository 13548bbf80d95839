"""`stbtools annotate align|check|review|apply`: template labels of partial clouds, and their review."""

from __future__ import annotations

from pathlib import Path

import typer

from stbtools.annotate import AnnotateConfig, CheckConfig, align_folder, check_folder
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
from stbtools.io.documents import DECISIONS, QA_FILE, as_json_value
from stbtools.review import ApplyConfig, apply_folder
from stbtools.review_server import DECISIONS_FILE, serve_review

app = typer_app("Label partial berry clouds with the CAD template, and review labels.")


@app.command()
@reports_errors
@stage_options(AnnotateConfig, ExecutionConfig, OutputOptions, omit=())  # the learned prior runs torch
def align(
    input: Path = typer.Argument(
        ..., metavar="INPUT", help="A partial cloud, or a folder of them (PLY, PCD, XYZ, or published .npz)."
    ),
    out_dir: Path = typer.Argument(..., metavar="OUT", help="Output folder: <stem>.json and <stem>.npz per sample."),
    as_json: bool = JSON_OPTION,
    *,
    configs: list,
) -> None:
    """Align the template to every partial cloud: global axis search, trimmed ICP, scores."""
    config, run, options = configs
    result = run_stage("align", align_folder, input, out_dir, config, run, options)
    s = result.summary
    lines = []
    if s.chamfer_median_m is not None and s.chamfer_worst_m is not None:
        lines.append(
            f"visible-side Chamfer median {1e3 * s.chamfer_median_m:.2f} mm, worst {1e3 * s.chamfer_worst_m:.2f} mm"
        )
    lines.append(
        f"{s.ambiguous} of {len(s.records)} poses ambiguous (near-best axes more than {s.ambiguous_deg:g} degrees apart): review them"
    )
    summarise(
        result.outcomes,
        out_dir,
        "partials",
        lines,
        next_step=f"stbtools annotate check {out_dir} {out_dir}-qa to review the labels",
        as_json=as_json,
    )


@app.command()
@reports_errors
@stage_options(CheckConfig, ExecutionConfig, OutputOptions)
def check(
    input: Path = typer.Argument(
        ..., metavar="INPUT", help="A folder of .npz pairs (published, or `annotate align` output)."
    ),
    out_dir: Path = typer.Argument(..., metavar="OUT", help="Output folder: qa.json, qa.html, renders/."),
    as_json: bool = JSON_OPTION,
    fail_on_flag: bool = typer.Option(False, "--fail-on-flag", help="Exit with status 1 when any label is flagged."),
    *,
    configs: list,
) -> None:
    """Review labels: partial-to-ground-truth distances, free-space violations, stale transforms."""
    config, run, options = configs
    result = run_stage("check", check_folder, input, out_dir, config, run, options)
    records = result.summary
    flagged = [r.sample for r in records if r.flagged]
    if as_json:
        print_json({"checked": len(records), "flagged": flagged, "records": as_json_value(records)})
    lines = [
        f"{len(flagged)} of {len(records)} flagged; review sheet {out_dir / 'qa.html'} ({out_dir / QA_FILE})",
    ]
    next_step = f"decide in {out_dir / 'review.html'}, export, then stbtools annotate apply DECISIONS {input} OUT"
    summarise(result.outcomes, out_dir, "labels", lines, next_step=next_step, quiet=as_json)
    if fail_on_flag and flagged:
        raise typer.Exit(1)


@app.command()
@reports_errors
def review(
    qa_dir: Path = typer.Argument(..., metavar="QA_DIR", help="An `annotate check` output folder."),
    port: int = typer.Option(0, "--port", min=0, max=65535, help="Port on 127.0.0.1; 0 picks a free one."),
    stop_after_s: float | None = typer.Option(
        None, "--stop-after-s", min=0, help="Stop after this many seconds (default: at Ctrl-C)."
    ),
) -> None:
    """Serve the review page on 127.0.0.1 only: every decision is saved to QA_DIR/decisions.json as it is made."""
    saved = qa_dir / DECISIONS_FILE
    try:
        serve_review(qa_dir, port, stop_after_s, lambda url: typer.echo(f"review page: {url} (decisions: {saved})"))
    except KeyboardInterrupt:
        pass
    typer.echo(f"stopped; next: stbtools annotate apply {saved} INPUT OUT")


@app.command()
@reports_errors
@stage_options(ApplyConfig, ExecutionConfig, OutputOptions, arguments=("decisions",))
def apply(
    input: Path = typer.Argument(..., metavar="INPUT", help="The folder of .npz pairs that was checked."),
    out_dir: Path = typer.Argument(..., metavar="OUT", help="Output folder: the corrected pairs and changes.json."),
    as_json: bool = JSON_OPTION,
    *,
    configs: list,
) -> None:
    """Write the pairs as the review page's decisions say: accepted as they are, fitted at the fitted
    pose, rejected left out; changes.json logs what changed."""
    config, run, options = configs
    result = run_stage("apply", apply_folder, input, out_dir, config, run, options)
    changes = result.summary.samples
    counts = {d: sum(c.decision == d for c in changes) for d in DECISIONS}
    undecided = sum(not c.decided for c in changes)
    line = (
        f"{counts['accept']} accepted, {counts['fitted']} moved to the fitted pose, "
        f"{counts['reject']} rejected ({undecided} without a decision: {config.undecided})"
    )
    summarise(
        result.outcomes,
        out_dir,
        "pairs",
        [line],
        next_step=f"stbtools annotate check {out_dir} {out_dir}-qa to check them again",
        as_json=as_json,
    )
