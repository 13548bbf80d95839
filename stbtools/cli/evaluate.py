"""`stbtools evaluate SCENES OUT`: offline grasp evaluation on scenes of known geometry."""

from __future__ import annotations

from pathlib import Path

import typer

from stbtools.batch import ExecutionConfig
from stbtools.cli.common import OutputOptions, reports_errors, run_stage, summarise, typer_app
from stbtools.config import cli_options
from stbtools.io.atomic import read_json
from stbtools.plan.evaluate import CONDITIONS, SUMMARY, EvaluateConfig, evaluate_folder

app = typer_app("Offline grasp evaluation.")


@app.command()
@reports_errors
@cli_options(EvaluateConfig, ExecutionConfig, OutputOptions)
def evaluate(
    scenes: Path = typer.Argument(..., help="Folder of scenes, one <scene>/truth.json each (see `synth clusters`)."),
    out: Path = typer.Argument(..., help="Output folder: summary.json and <scene>.json."),
    *,
    configs: list,
) -> None:
    """Plan every detected ripe berry under the partial, completed and oracle obstacle conditions and
    judge each attempt against the true geometry: rho_a, rho_s, rho_s/rho_a, rho_h."""
    config, run, options = configs
    outcomes = run_stage("evaluate", evaluate_folder, scenes, out, config, run, options)
    lines = []
    conditions = read_json(out / SUMMARY)["conditions"]
    for condition in CONDITIONS:
        row = conditions[condition]
        lines.append(
            f"{condition}: {row['detections']} detections, {row['attempts']} attempts, {row['successes']} "
            f"successes, {row['hits']} hits; rho_a {row['rho_a']}, rho_s {row['rho_s']}, rho_h {row['rho_h']}"
        )
    summarise(outcomes, out, "scenes", lines)
