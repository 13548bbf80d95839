"""`stbtools report RESULTS OUT [--baseline OTHER] [--pairs PAIRS]`: HTML, Markdown and JSON reports."""

from __future__ import annotations

from pathlib import Path

import typer

from stbtools.cli.common import (
    JSON_OPTION,
    error_line,
    out,
    print_json,
    printable,
    reports_errors,
    typer_app,
    warning_line,
)
from stbtools.report import write_report

app = typer_app("HTML, Markdown and JSON reports of a results folder.")


@app.command()
@reports_errors
def report(
    results: Path = typer.Argument(
        ..., metavar="RESULTS", help="A folder of stbtools results (searched for every manifest.json)."
    ),
    out_dir: Path = typer.Argument(
        ..., metavar="OUT", help="Report folder: index.html, report.md, report.json, figures/."
    ),
    baseline: Path = typer.Option(
        None,
        help="Another results folder to compare with: samples are matched by their partial cloud's content, "
        "and a name both have for different berries is listed as not compared (exit status 1); grasp "
        "evaluations are paired by detection, scene by scene (its files' hash).",
    ),
    pairs: list[Path] = typer.Option(
        [],
        "--pairs",
        help="A folder (or file) of the completions' input pairs, looked in before where the complete stage "
        "read them (its manifest); give it again for more.",
    ),
    overwrite: bool = typer.Option(False, help="Replace a report already in OUT."),
    as_json: bool = JSON_OPTION,
) -> None:
    """Dataset summary and provenance, completion metrics with their definitions, distributions,
    renders of the best and worst samples, QA flags, planning per condition and failures."""
    doc = write_report(results, out_dir, baseline, overwrite, pairs)
    not_compared = 0
    for c in doc["completion"] if not as_json else ():
        out.print(
            f"{c['method']}: {c['samples']} samples ({c['berries']} distinct berries), mean CD-L1 "
            + (f"{c['cd_l1_mm']['mean']:.2f} mm" if c["samples"] else "-")
        )
    for c in (doc["baseline"] or {}).get("completion", []):
        if c["left_out"]:
            warning_line(f"{c['method']}: compared on the {c['shared_samples']} samples both folders have; "
                         f"{c['left_out']} in one only were left out")  # fmt: skip
        for sample in c["not_compared"]:
            error_line(f"{c['method']}: {sample['sample']} not compared: {sample['reason']}")
        not_compared += len(c["not_compared"])
    for p in (doc["baseline"] or {}).get("planning", []):
        paired = p["paired"]
        if not as_json:
            out.print(
                f"{printable(p['condition'])}: on {paired['detections']} paired detections, clean successes here only "
                f"{paired['clean']['current_only']}, in the baseline only {paired['clean']['baseline_only']} "
                f"(exact McNemar p = {paired['clean']['p_value']:.3f})"
            )
        for scene in paired["not_compared_scenes"]:
            error_line(f"{p['condition']}: scene {scene} not compared: other scene files under the same name")
        not_compared += len(paired["not_compared_scenes"])
    if doc["missing"]:
        warning_line(f"{len(doc['missing'])} missing or unreadable parts (listed in the report)")
    if as_json:
        print_json(doc)
    else:
        out.print(f"report: {printable((out_dir / 'index.html').resolve())}")
    if not_compared:
        raise typer.Exit(1)
