"""`stbtools report RESULTS OUT [--baseline OTHER]`: HTML, Markdown and JSON reports."""

from __future__ import annotations

from pathlib import Path

import typer

from stbtools.cli.common import error_line, out, reports_errors, typer_app
from stbtools.report import write_report

app = typer_app("HTML, Markdown and JSON reports of a results folder.")


@app.command()
@reports_errors
def report(
    results: Path = typer.Argument(..., help="A folder of stbtools results (searched for every manifest.json)."),
    out_dir: Path = typer.Argument(
        ..., metavar="OUT", help="Report folder: index.html, report.md, report.json, figures/."
    ),
    baseline: Path = typer.Option(None, help="Another results folder to compare with, side by side."),
    overwrite: bool = typer.Option(False, help="Replace a report already in OUT."),
) -> None:
    """Dataset summary and provenance, completion metrics with their definitions, distributions,
    renders of the best and worst samples, QA flags, planning per condition and failures."""
    doc = write_report(results, out_dir, baseline, overwrite)
    for c in doc["completion"]:
        out.print(
            f"{c['method']}: {c['samples']} samples, mean CD-L1 "
            + (f"{c['cd_l1_mm']['mean']:.2f} mm" if c["samples"] else "-")
        )
    for c in (doc["baseline"] or {}).get("completion", []):
        if c["left_out"]:
            error_line(f"{c['method']}: compared on the {c['shared_samples']} samples both folders have; "
                       f"{c['left_out']} in one only were left out")  # fmt: skip
    if doc["missing"]:
        error_line(f"{len(doc['missing'])} missing or unreadable parts (listed in the report)")
    out.print(f"report: {(out_dir / 'index.html').resolve()}")
