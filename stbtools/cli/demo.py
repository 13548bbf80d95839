"""`stbtools demo OUT`: the method on built-in synthetic data, judged against its ground truth."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from stbtools.cli.common import batch_progress, out, reports_errors
from stbtools.demo import run_demo


@reports_errors
def demo(
    out_dir: Path = typer.Argument(Path("demo-out"), metavar="OUT", help="Folder for the demo's data and results."),
    frames: int = typer.Option(3, min=1, help="Synthetic frames to generate."),
    seed: int = typer.Option(0, help="Seed of the synthetic scenes; the same seed gives the same bytes."),
) -> None:
    """Generate RGB-D frames of known berries, denoise and segment them, and compare with the truth."""
    with batch_progress("denoise + segment", 2 * frames) as advance:
        summary = run_demo(out_dir, seed, frames, advance)
    table = Table(title="Segmented berries against the synthetic ground truth")
    for column in ("frame", "berry", "kind", "found", "label", "points", "kept", "mean err mm", "max err mm"):
        table.add_column(column, justify="right")
    for r in summary["berries"]:
        if r["found"]:
            table.add_row(r["frame"], str(r["berry"]), r["kind"], "yes", "ok" if r["label_ok"] else "WRONG",
                          str(r["points"]), f"{r['kept']:.0%}", f"{r['mean_error_mm']:.2f}", f"{r['max_error_mm']:.2f}")
        else:
            table.add_row(r["frame"], str(r["berry"]), r["kind"], "[red]no[/]", "", "", "", "", "")
    out.print(table)
    out.print(
        f"{summary['berries_found']} of {summary['berries_visible']} visible berries found, "
        f"{summary['labels_correct']} labelled right; every point within {summary['max_error_mm']:.2f} mm "
        f"of its berry's true surface."
    )
    out.print(f"results in {out_dir}/ (frames/, denoised/, segmented/, summary.json)")
