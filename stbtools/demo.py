"""The built-in demo, ``stbtools demo OUT``: every stage on a small synthetic dataset made from a
shipped CAD template, and the report.

Layout of ``OUT``::

    results/dataset/          `synth scenes`: frames, masks, truth, pairs (all in pairs/test), USD
    results/run/              `stbtools run` on the dataset's frames: denoise, segment, complete, plan
    results/complete/<m>/     `complete` of every pair with each completion method m that builds here
    results/clusters/         dense ellipsoid clusters of known geometry (`plan clusters`)
    results/plan-evaluate/    `plan evaluate` of the clusters: partial, completed (the default method), oracle obstacles
    report/                   `stbtools report results report`: index.html, report.md, report.json
    summary.json              the headline numbers

"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

from stbtools.batch import Outcome
from stbtools.complete import CompleteConfig, available_methods
from stbtools.complete.run import complete_folder
from stbtools.config import Range, check_config
from stbtools.errors import InputError
from stbtools.io.documents import SUMMARY_FILE, DemoSummary, write_demo_summary
from stbtools.pipeline import PipelineConfig, run_folder
from stbtools.plan.evaluate import EvaluateConfig, evaluate_folder
from stbtools.report import write_report
from stbtools.synth.dataset import DatasetConfig, SynthConfig, synthesize_folder
from stbtools.synth.ellipsoid_scenes import ClustersConfig, clusters_folder
from stbtools.synth.scene import SceneConfig


@dataclass(frozen=True)
class DemoConfig:
    """The built-in demo: how much synthetic data, and its seed."""

    scenes: Annotated[int, Range(1, 1000)] = 6
    """Synthetic scenes to generate (from the shipped CAD template)."""
    clusters: Annotated[int, Range(1, 1000)] = 4
    """Dense berry clusters for the offline grasp evaluation."""
    seed: int = 0
    """Seed of the synthetic data; the same seed gives the same bytes."""

    def __post_init__(self) -> None:
        check_config(self)


def run_demo(
    out: str | Path,
    config: DemoConfig = DemoConfig(),
    *,
    on_step: Callable[[str, int], None] = lambda step, total: None,
    on_outcome: Callable[[Outcome], None] | None = None,
) -> DemoSummary:
    """Make the synthetic data, run every stage and write the report into ``out`` (see the module
    docstring); returns the summary written to ``out/summary.json``. ``on_step`` hears each step
    and how many samples it has, ``on_outcome`` each sample as it finishes."""
    out = Path(out)
    if out.exists() and any(out.iterdir()) and not (out / "summary.json").exists():
        raise InputError("demo output folder is not empty; choose a new folder", out)
    results = out / "results"
    dataset = results / "dataset"
    on_step("synthesise scenes", config.scenes)
    synth = SynthConfig(
        count=config.scenes,
        seed=config.seed,
        scene=SceneConfig(template="default"),
        dataset=DatasetConfig(train_fraction=0.0, val_fraction=0.0),
    )
    synthesized = synthesize_folder(dataset, synth, overwrite=True, on_outcome=on_outcome)
    outcomes = synthesized.outcomes
    methods = available_methods()
    method = methods[0]  # the most accurate that builds here
    on_step("run: segment, complete, plan", 3 * config.scenes)
    pipeline = PipelineConfig(complete=CompleteConfig(method))
    run = run_folder(dataset / "frames", results / "run", pipeline, overwrite=True, on_outcome=on_outcome)
    outcomes += run.outcomes
    pairs = synthesized.summary.counts["pairs"]
    for name in methods:
        on_step(f"complete ({name})", pairs)
        outcomes += complete_folder(
            dataset / "pairs" / "test",
            results / "complete" / name,
            CompleteConfig(name),
            overwrite=True,
            on_outcome=on_outcome,
        ).outcomes
    on_step("dense clusters", config.clusters)
    outcomes += clusters_folder(
        results / "clusters",
        ClustersConfig(count=config.clusters, seed=config.seed),
        overwrite=True,
        on_outcome=on_outcome,
    )
    on_step("grasp evaluation", config.clusters)
    evaluation = evaluate_folder(
        results / "clusters",
        results / "plan-evaluate",
        EvaluateConfig(segment=pipeline.segment, complete=pipeline.complete, plan=pipeline.plan),  # what run ran
        overwrite=True,
        on_outcome=on_outcome,
    )
    outcomes += evaluation.outcomes
    on_step("report", 1)
    report = write_report(results, out / "report", overwrite=True)
    if on_outcome:
        on_outcome(Outcome("report", "done"))
    summary = DemoSummary(
        seed=config.seed,
        scenes=config.scenes,
        pairs=pairs,
        completion_cd_l1_mm={c["method"]: c["cd_l1_mm"]["mean"] for c in report["completion"]},
        completion_cd_l1_fps_mm={c["method"]: c["cd_l1_fps_mm"]["mean"] for c in report["completion"]},
        frames_planned=run.summary.planned,
        frames=len(run.summary.per_frame),
        planning=evaluation.summary.conditions,
        failed_samples=[o.sample for o in outcomes if o.status == "failed"],
        missing=report["missing"],
        report=str((out / "report" / "index.html").resolve()),
    )
    write_demo_summary(out / SUMMARY_FILE, summary)
    return summary
