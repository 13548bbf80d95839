"""`stbtools demo OUT`: every stage on a small synthetic dataset, and the report."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from stbtools.cli.common import out, reports_errors
from stbtools.demo import run_demo


@reports_errors
def demo(
    out_dir: Path = typer.Argument(Path("demo-out"), metavar="OUT", help="Folder for the demo's data, results and report."),
    scenes: int = typer.Option(6, min=1, help="Synthetic scenes to generate (from the shipped CAD template)."),
    clusters: int = typer.Option(4, min=1, help="Dense berry clusters for the offline grasp evaluation."),
    seed: int = typer.Option(0, help="Seed of the synthetic data; the same seed gives the same bytes."),
) -> None:
    """Make synthetic RGB-D scenes, run denoise, segment, complete and plan on them, evaluate
    completion and grasping against the ground truth, and write the report."""
    with out.status("demo: synthesise, denoise, segment, complete, plan, evaluate, report"):
        summary = run_demo(out_dir, seed, scenes, clusters)
    table = Table(title=f"Completion of {summary['pairs']} synthetic partials against their ground truth")
    table.add_column("method")
    table.add_column("mean CD-L1 (mm)", justify="right")
    table.add_column("at the ground truth's size", justify="right")
    for method, value in summary["completion_cd_l1_mm"].items():
        table.add_row(method, f"{value:.2f}", f"{summary['completion_cd_l1_fps_mm'][method]:.2f}")
    out.print(table)
    for condition, row in summary["planning"].items():
        out.print(f"grasping, {condition} obstacles: {row['successes']} of {row['detections']} ripe berries grasped, "
                  f"{row['hits']} of {row['attempts']} paths touched another berry")  # fmt: skip
    out.print(f"{summary['frames_planned']} of {summary['frames']} frames got a grasp trajectory (`stbtools run`).")
    if summary["failed_samples"] or summary["missing"]:
        out.print(f"[red]{len(summary['failed_samples'])} failed samples, {len(summary['missing'])} missing parts[/]")
    out.print(f"report: {summary['report']}")
