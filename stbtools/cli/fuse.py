"""`stbtools fuse SEGMENTED OUT --frames FRAMES`: the registered views of each scene fused."""

from __future__ import annotations

from collections import Counter
from functools import partial
from pathlib import Path

import typer

from stbtools.batch import ExecutionConfig
from stbtools.cli.common import (
    JSON_OPTION,
    OutputOptions,
    reports_errors,
    run_stage,
    stage_options,
    summarise,
    typer_app,
)
from stbtools.fuse import FuseConfig, fuse_folder
from stbtools.io.documents import INSTANCES_FILE, read_instances

app = typer_app("Fuse the registered views of each scene.")


@app.command()
@reports_errors
@stage_options(FuseConfig, ExecutionConfig, OutputOptions)
def fuse(
    segmented: Path = typer.Argument(..., help="`stbtools segment` output of FRAMES: <frame>/instances.json."),
    out: Path = typer.Argument(..., help="Output folder: <scene>/instances.json and one PLY per berry."),
    frames: Path = typer.Option(
        ...,
        "--frames",
        help="The frames folder that was segmented: frames.json's scene and camera_to_base of each frame.",
    ),
    as_json: bool = JSON_OPTION,
    *,
    configs: list,
) -> None:
    """Merge each berry's points of every view of its scene in view 0's camera frame, as `run` does
    before completion: berries found again by id or by centroid, each one's views recorded."""
    config, run, options = configs
    outcomes = run_stage("fuse", partial(fuse_folder, frames=frames), segmented, out, config, run, options)
    views: Counter[int] = Counter()
    several = False  # whether any scene had two or more views to fuse
    for outcome in outcomes:
        if outcome.status != "failed":
            index = read_instances(out / outcome.sample / INSTANCES_FILE)
            several |= len(index.views or ()) > 1
            views.update(len(r.views or ()) for r in index.instances)
    lines = [
        f"{sum(views.values())} berries: "
        + ", ".join(f"{n} seen in {k} view{'s' if k != 1 else ''}" for k, n in sorted(views.items(), reverse=True))
    ]
    if not several:
        lines.append(f"no scene of {frames} has two or more registered views (frames.json's scene and "
                     "camera_to_base): every frame stands alone")  # fmt: skip
    summarise(outcomes, out, "scenes", lines, next_step=f"stbtools complete {out} {out}-completed", as_json=as_json)
