"""``stbtools view INPUT OUT``: pictures of partial clouds, their completions and their truth.

Each sample becomes ``OUT/<stem>.png``: three views (camera, side, above), the partial in red, the
ground truth (where the file holds one) in grey, and the completion (from ``--completed``, a
``stbtools complete`` output folder or one cloud file) with each point coloured by its distance
to the truth, a colour bar in mm.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

from stbtools.batch import Outcome, OutputFolder, Sample, run_batch
from stbtools.config import Range, check_config, to_dict
from stbtools.errors import InputError
from stbtools.io.clouds import CLOUD_SUFFIXES, read_cloud, read_partial
from stbtools.io.paths import input_files
from stbtools.optional import require
from stbtools.report.plots import render_sample


@dataclass(frozen=True)
class ViewConfig:
    """The `view` stage: what is drawn beside the partials, and how large."""

    completed: str = ""
    """Completions to draw: a `stbtools complete` output folder (<stem>.ply per partial) or one
    cloud file; empty: the partial and its truth only."""
    size: Annotated[float, Range(0.5, 4)] = 1.0
    """Scale of each picture (1: 1200 x 420 pixels)."""
    colour: Literal["error", "sigma"] = "error"
    """What colours the completed points: error (the distance to the ground truth) or sigma (the
    completion's own uncertainty, for completions that carry one)."""

    def __post_init__(self) -> None:
        check_config(self)


def view_folder(
    src: str | Path,
    out: str | Path,
    config: ViewConfig = ViewConfig(),
    *,
    overwrite: bool = False,
    on_outcome: Callable[[Outcome], None] | None = None,
) -> list[Outcome]:
    """Draw every partial of ``src`` (one cloud or pair file, or a folder of them) into
    ``out/<stem>.png`` (see the module docstring)."""
    require("matplotlib", "report")  # before any work
    files = input_files(src, CLOUD_SUFFIXES, "partial clouds")
    completed = Path(config.completed) if config.completed else None
    if completed is not None and not completed.exists():
        raise InputError("no such file or folder", completed)

    def completion_of(path: Path) -> tuple[Path, ...]:
        if completed is None:
            return ()
        found = completed if completed.is_file() else completed / f"{path.stem}.ply"
        return (found,) if found.is_file() else ()

    sources = [Path(src), *([completed] if completed else [])]
    output = OutputFolder(out, "view", to_dict(config), overwrite, inputs=sources)

    def process(sample: Sample) -> list[str]:
        pair = read_partial(sample.inputs[0])
        clouds = {"partial": pair.partial}
        if pair.complete is not None:
            clouds["ground truth"] = pair.complete
        sigma = None
        if len(sample.inputs) > 1:
            completion = read_cloud(sample.inputs[1])
            clouds["completed"], sigma = completion.points, completion.sigma_mm
            if config.colour == "sigma" and sigma is None:
                raise InputError(
                    "the completion carries no sigma to colour by (--colour error shows the error)", sample.inputs[1]
                )
        elif completed is not None:
            raise InputError(f"no completion {sample.id}.ply", completed)
        shown = sigma if config.colour == "sigma" else None
        render_sample(output.root / f"{sample.id}.png", sample.id, clouds, config.size, sigma_mm=shown)
        return [f"{sample.id}.png"]

    return run_batch([Sample(p.stem, (p, *completion_of(p))) for p in files], process, output, on_outcome)
