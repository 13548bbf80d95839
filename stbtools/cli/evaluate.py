"""`stbtools evaluate SCENES OUT`: offline grasp evaluation on scenes of known geometry."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import typer

from stbtools.batch import ExecutionConfig
from stbtools.cli.common import (
    JSON_OPTION,
    SET_OPTION,
    OutputOptions,
    counted,
    print_json,
    rate,
    reports_errors,
    run_stage,
    stage_options,
    summarise,
    typer_app,
    with_settings,
)
from stbtools.io.documents import as_json_value
from stbtools.pipeline import read_config
from stbtools.plan.evaluate import EvaluateConfig, evaluate_folder

app = typer_app("Offline grasp evaluation.")


def _by_cause(counts: dict[str, int] | None) -> str:
    return f" (by cause: {', '.join(f'{k} {v}' for k, v in counts.items())})" if counts else ""


@app.command()
@reports_errors
@stage_options(EvaluateConfig, ExecutionConfig, OutputOptions, omit=("segment", "complete", "plan"))
def evaluate(
    scenes: Path = typer.Argument(
        ...,
        help="A `synth scenes` output (truth/, scenes/, frames/) or a folder of <scene>/truth.json (`synth clusters`).",
    ),
    out: Path = typer.Argument(
        ..., help="Output folder: summary.json, <scene>.json and <scene>/<condition>/<target>/plan.json."
    ),
    pipeline_config: Path = typer.Option(
        None,
        "--config",
        help="The TOML file of `stbtools run` ([segment], [complete], [plan]): the scenes are perceived, "
        "completed and planned as run does with it; missing keys take the published defaults.",
        rich_help_panel="Input",
    ),
    settings: list[str] = SET_OPTION,
    as_json: bool = JSON_OPTION,
    *,
    configs: list,
) -> None:
    """Check every detected ripe berry for reachability on the true geometry, plan it under the
    partial, partial_centred, completed, completed_sigma (completions grown by their sigma, the
    surest berry first), completed_unknown (unknown space an obstacle) and oracle obstacle
    conditions, at each number of views (--views 1,2,3), and judge each attempt against the true
    geometry: rho_a, rho_s (and clean successes: no berry hit), rho_s/rho_a, rho_h with hits by
    cause, leaf and stem contacts, failures by cause."""
    config, run, options = configs
    pipeline = with_settings(read_config(pipeline_config), settings)
    config = replace(config, segment=pipeline.segment, complete=pipeline.complete, plan=pipeline.plan)
    result = run_stage("evaluate", evaluate_folder, scenes, out, config, run, options)
    lines = []
    for condition, row in result.summary.conditions.items():
        causes = ", ".join(f"{k} {v}" for k, v in row.failures.items() if v)
        lines.append(
            f"{condition}: {counted(row.detections, 'detection')} ({row.reachable} reachable); "
            f"planned (rho_a) {rate(row.attempts, row.detections)}, grasped (rho_s) {rate(row.successes, row.detections)}, "
            f"clean (no berry hit) {rate(row.clean_successes or 0, row.detections)}, "
            f"berry hit (rho_h) {rate(row.hits, row.attempts)} of the attempts"
            f"{_by_cause(row.hits_by_cause)}; "
            f"{counted(row.leaf_stem_contacts, 'leaf/stem contact')}; failures: {causes or 'none'}"
        )
    for key, paired in result.summary.comparison.items():
        if key.startswith("paired_"):
            clean = paired["clean"]
            lines.append(
                f"{key.removeprefix('paired_')} against {paired['partial']} on the same {paired['detections']} "
                f"detections: clean successes under it alone {clean['completed_only']}, under {paired['partial']} "
                f"alone {clean['partial_only']} (exact McNemar p = {clean['p_value']:.3f})"
            )
    if config.conditions == "auto" and "completed_sigma" not in config.condition_names:
        why = (
            "completions from --completed carry no promise of sigma (name it in --conditions to have it)"
            if config.completed
            else f"the completion method {config.complete.method} gives no per-point sigma (learned does)"
        )
        lines.append(f"completed_sigma left out: {why}")
    if as_json:
        print_json(as_json_value(result.summary))
    summarise(result.outcomes, out, "scenes", lines, next_step=f"stbtools report {out} {out}-report", quiet=as_json)
