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

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np

from stbtools.batch import Outcome
from stbtools.complete import METHODS, make_completer
from stbtools.complete.run import complete_folder
from stbtools.data import template_path
from stbtools.errors import InputError, StbError
from stbtools.io.atomic import read_json, write_json
from stbtools.io.images import read_image
from stbtools.io.scene import INSTANCES_FILE, read_scene
from stbtools.io.truth import read_truth
from stbtools.pipeline import default_method, run_pipeline
from stbtools.plan.evaluate import EvaluateConfig, evaluate_scenes
from stbtools.report import write_report
from stbtools.synth.ellipsoid_scenes import TRUTH_FOLDER, write_cluster_scenes
from stbtools.synth.dataset import DatasetConfig, synth_scenes
from stbtools.synth.scene import SceneConfig


def evaluate_segmentation(frames_dir: str | Path, segmented_dir: str | Path) -> list[dict]:
    """Judge segment output against the truth of synthetic frames (:func:`write_frames`): per
    berry, whether it was found with the right label, the share of its visible pixels kept as
    points, and how far its points lie from the true surface (mm)."""
    frames_dir, segmented_dir = Path(frames_dir), Path(segmented_dir)
    rows = []
    for truth_file in sorted((frames_dir / TRUTH_FOLDER).glob("*.json")):
        frame_id = truth_file.stem
        truth = read_truth(truth_file, frame_id)
        ids = read_image(frames_dir / "masks" / f"{frame_id}.png", color=False)
        found = {b.id: b for b in read_scene(segmented_dir / frame_id / INSTANCES_FILE).berries}
        for k, berry in zip(truth.ids, truth.berries):
            visible = int((ids == k).sum())
            if visible == 0:
                continue
            row = {"frame": frame_id, "berry": k, "label": berry.kind, "visible_px": visible, "found": k in found}
            if k in found:
                points = found[k].points
                error_mm = berry.surface_distance(points) * 1000
                row |= {"label_ok": found[k].label == berry.kind, "points": len(points),
                        "kept": len(points) / visible, "max_error_mm": float(error_mm.max()),
                        "mean_error_mm": float(error_mm.mean())}  # fmt: skip
            rows.append(row)
    return rows


def available_methods() -> list[str]:
    """The completion methods that can be built here, in :data:`METHODS` order."""
    names = []
    for name in METHODS:
        try:
            make_completer(name)
        except (StbError, ImportError):
            continue
        names.append(name)
    return names


def run_demo(
    out: str | Path, seed: int = 0, scenes: int = 6, clusters: int = 4,
    on_outcome: Callable[[Outcome | None], None] = lambda o: None,
) -> dict:  # fmt: skip
    """Make the synthetic data, run every stage and write the report into ``out`` (see the module
    docstring); returns the summary written to ``out/summary.json``."""
    out = Path(out)
    if out.exists() and any(out.iterdir()) and not (out / "summary.json").exists():
        raise InputError("demo output folder is not empty; choose a new folder", out)
    template = template_path("default")
    results = out / "results"
    dataset = results / "dataset"
    outcomes = synth_scenes(dataset, scenes, seed, SceneConfig(template=str(template)),
                            dataset=DatasetConfig(train_fraction=0.0, val_fraction=0.0), overwrite=True,
                            on_outcome=on_outcome)  # fmt: skip
    run = run_pipeline(dataset / "frames", results / "run", overwrite=True, on_outcome=on_outcome)
    methods = available_methods()
    for method in methods:
        outcomes += complete_folder(dataset / "pairs" / "test", results / "complete" / method, method,
                                    overwrite=True, on_outcome=on_outcome)  # fmt: skip
    if (results / "clusters").exists():  # plan clusters refuses a non-empty folder; these are ours
        shutil.rmtree(results / "clusters")
    write_cluster_scenes(results / "clusters", clusters, seed)
    evaluation = evaluate_scenes(results / "clusters", results / "plan-evaluate",
                                 config=EvaluateConfig(completion_method=default_method()), overwrite=True,
                                 on_outcome=on_outcome)  # fmt: skip
    report = write_report(results, out / "report", overwrite=True)
    summary = {
        "seed": seed,
        "scenes": scenes,
        "pairs": json.loads((dataset / "dataset.json").read_text())["counts"]["pairs"],
        "completion_cd_l1_mm": {c["method"]: c["cd_l1_mm"]["mean"] for c in report["completion"]},
        "completion_cd_l1_fps_mm": {c["method"]: c["cd_l1_fps_mm"]["mean"] for c in report["completion"]},
        "frames_planned": run["planned"],
        "frames": len(run["per_frame"]),
        "planning": evaluation["conditions"],
        "failed_samples": [o.sample for o in outcomes if o.status == "failed"] + [f["sample"] for f in run["failed"]],
        "missing": report["missing"],
        "report": str((out / "report" / "index.html").resolve()),
    }
    write_json(out / "summary.json", summary)
    return summary
