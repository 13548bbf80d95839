"""`stbtools plan SCENE OUT`, `stbtools plan evaluate SCENES OUT`, `stbtools plan clusters OUT`."""

from __future__ import annotations

from pathlib import Path

import typer

from stbtools.batch import OutputFolder, Sample, run_batch
from stbtools.cli.common import DefaultCommandGroup, batch_progress, reports_errors, summarise
from stbtools.cli.common import out as stdout
from stbtools.config import cli_options, to_dict
from stbtools.errors import InputError
from stbtools.io.atomic import write_json
from stbtools.plan.evaluate import EvaluateConfig, evaluate_scenes
from stbtools.synth.ellipsoid_scenes import write_cluster_scenes
from stbtools.plan.planner import PlanConfig, make_robot, plan_scene
from stbtools.io.scene import SCENE_FILES, read_scene, scene_file


app = typer.Typer(cls=DefaultCommandGroup, no_args_is_help=True, add_completion=False,
                  help="Grasp planning for the Unitree Z1: plan SCENE OUT, or evaluate offline.")  # fmt: skip


@app.command("run")
@reports_errors
@cli_options(PlanConfig)
def plan(
    scene: Path = typer.Argument(..., help="A scene.json or instances.json, a folder holding one, or a segment "
                                 "output folder (one <frame>/instances.json each)."),
    out: Path = typer.Argument(..., help="Output folder: plan.json and occupancy.npz (per frame for a segment folder)."),
    overwrite: bool = typer.Option(False, help="Discard results made here with another config or other inputs."),
    *,
    configs: list,
) -> None:
    """Plan a grasp of the ripe berry nearest the gripper: target, occupancy map, grasp, IK, path."""
    config = configs[0]
    files = _scene_files(scene)
    single = len(files) == 1 and (scene.is_file() or scene_file(scene) == files[0])
    scenes = {f: read_scene(f) for f in files} if single else {}  # a bad single file fails here, with its name
    output = OutputFolder(out, "plan", {"plan": to_dict(config)}, overwrite, inputs=(scene,))

    def process(sample: Sample) -> list[str]:
        parsed = scenes.get(sample.inputs[0]) or read_scene(sample.inputs[0])
        prefix = "" if single else f"{sample.id}/"
        result = plan_scene(parsed, config)
        result.occupancy.save(output.root / f"{prefix}occupancy.npz")
        doc = result.to_dict(make_robot(parsed, config)) | {"scene": str(sample.inputs[0]), "occupancy_file": "occupancy.npz"}
        write_json(output.root / f"{prefix}plan.json", doc)
        if not single or result.trajectory is None:
            stdout.print(f"{sample.id}: " + (f"target {result.target_id}, {len(result.trajectory)} waypoints"
                                          if result.trajectory is not None else f"no plan: {result.reason}"))  # fmt: skip
        return [f"{prefix}occupancy.npz", f"{prefix}plan.json"]

    samples = [Sample(f.parent.name, (f,)) for f in files]
    with batch_progress("plan", len(samples)) as advance:
        outcomes = run_batch(samples, process, output, advance)
    summarise(outcomes, out, "plans")


@app.command("evaluate")
@reports_errors
@cli_options(PlanConfig, EvaluateConfig)
def evaluate(
    scenes: Path = typer.Argument(..., help="Folder of scenes, one <scene>/truth.json each (see `plan clusters`)."),
    out: Path = typer.Argument(..., help="Output folder: summary.json and <scene>.json."),
    completed: Path = typer.Option(None, help="Completed clouds, <completed>/<scene>/<id>.ply, for the completed "
                                   "condition; without it the partials are completed with --completion-method."),
    overwrite: bool = typer.Option(False, help="Discard results made here with another config or other inputs."),
    *,
    configs: list,
) -> None:
    """Plan every detected ripe berry under the partial, completed and oracle obstacle conditions and
    judge each attempt against the true geometry: rho_a, rho_s, rho_s/rho_a, rho_h."""
    plan_config, config = configs
    count = len(list(scenes.glob("*/truth.json")))
    with batch_progress("evaluate", count) as advance:
        summary = evaluate_scenes(scenes, out, plan_config, config, completed, overwrite, advance)
    for condition, row in summary["conditions"].items():
        stdout.print(f"{condition:>9}: {row['detections']} detections, {row['attempts']} attempts, "
                  f"{row['successes']} successes, {row['hits']} hits; rho_a {row['rho_a']}, rho_s {row['rho_s']}, "
                  f"rho_h {row['rho_h']}")  # fmt: skip
    if summary["failed"]:
        for failure in summary["failed"]:
            stdout.print(f"failed: {failure['scene']}: {failure['message']}")
        raise typer.Exit(1)


@app.command("clusters")
@reports_errors
def clusters(
    out: Path = typer.Argument(..., help="Output folder: <scene>/truth.json, scene.json and partial/<id>.ply."),
    count: int = typer.Option(20, min=1, help="Scenes to write."),
    berries: int = typer.Option(6, min=1, help="Berries per cluster."),
    seed: int = typer.Option(0, help="Seed of the first scene; scene k uses seed + k."),
) -> None:
    """Write dense synthetic clusters of ellipsoid berries with their exact geometry."""
    if out.exists() and any(out.iterdir()):
        raise InputError("output folder is not empty; choose an empty folder", out)
    folders = write_cluster_scenes(out, count, seed, berries)
    stdout.print(f"written {len(folders)} cluster scenes to {out}")


def _scene_files(path: Path) -> list[Path]:
    """The scene files SCENE names: one file, a folder holding one, or one per subfolder."""
    if not path.is_dir() or any((path / name).is_file() for name in SCENE_FILES):
        return [scene_file(path)]
    found = [next(sub / n for n in SCENE_FILES if (sub / n).is_file())
             for sub in sorted(path.iterdir()) if sub.is_dir() and any((sub / n).is_file() for n in SCENE_FILES)]  # fmt: skip
    if not found:
        raise InputError(f"no {' or '.join(SCENE_FILES)} in the folder or its subfolders", path)
    return found
