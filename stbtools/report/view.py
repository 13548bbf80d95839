"""``stbtools view INPUT OUT``: pictures of partial clouds, their completions and their truth.

Each sample becomes ``OUT/<stem>.png``: three views (camera, side, above), the partial in red, the
ground truth (where the file holds one) in grey, and the completion (from ``--completed``, a
``stbtools complete`` output folder or one cloud file) with each point coloured by its distance
to the truth, a colour bar in mm; the title names the sample, the method (from the completions'
manifest) and its CD-L1. ``OUT/index.html`` shows every picture as a thumbnail.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from html import escape
from pathlib import Path
from typing import Annotated, Literal
from urllib.parse import quote

from stbtools.batch import Outcome, OutputFolder, Sample, run_batch
from stbtools.config import Range, check_config, to_dict
from stbtools.errors import InputError, StbError
from stbtools.io.atomic import write_bytes
from stbtools.io.clouds import CLOUD_SUFFIXES, read_cloud, read_partial
from stbtools.io.manifest import MANIFEST, read_manifest
from stbtools.io.paths import input_files
from stbtools.metrics import chamfer_l1
from stbtools.optional import require
from stbtools.report.plots import render_sample

INDEX_FILE = "index.html"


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

    method = _method(completed)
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
        render_sample(
            output.root / f"{sample.id}.png", _title(sample.id, method, clouds), clouds, config.size, sigma_mm=shown
        )
        return [f"{sample.id}.png"]

    outcomes = run_batch([Sample(p.stem, (p, *completion_of(p))) for p in files], process, output, on_outcome)
    write_index(output.root, sorted(o.sample for o in outcomes if o.status != "failed"))
    return outcomes


def _method(completed: Path | None) -> str:
    """The completion method named by the manifest of a `stbtools complete` folder ("" if none)."""
    folder = completed if completed is None or completed.is_dir() else completed.parent
    if folder is None or not (folder / MANIFEST).is_file():
        return ""
    try:
        method = read_manifest(folder / MANIFEST).config.get("method")
    except StbError:  # a picture's title is not worth refusing the folder
        return ""
    return method if isinstance(method, str) else ""


def _title(sample: str, method: str, clouds: dict) -> str:
    """The sample, the method that completed it and its CD-L1 where the truth is known."""
    parts = [sample]
    if "completed" in clouds:
        parts.append(method or "completed")
        if "ground truth" in clouds:
            parts.append(f"CD-L1 {1e3 * chamfer_l1(clouds['completed'], clouds['ground truth']):.2f} mm")
    return " · ".join(parts)


def write_index(folder: Path, stems: list[str]) -> None:
    """``index.html``: every picture of the folder as a thumbnail linking to it, with its name."""
    figures = "\n".join(
        f'<figure><a href="{quote(s)}.png"><img src="{quote(s)}.png" loading="lazy" alt="{escape(s)}"></a>'
        f"<figcaption>{escape(s)}</figcaption></figure>"
        for s in stems
    )
    page = (
        '<!doctype html>\n<html lang="en"><head><meta charset="utf-8"><title>stbtools view</title><style>'
        "body{font-family:sans-serif;margin:1em}figure{display:inline-block;margin:.4em;width:400px}"
        "img{width:400px;border:1px solid #ccc}figcaption{font-size:.85em;word-break:break-all}</style></head>"
        f"<body><h1>{len(stems)} pictures</h1>\n{figures}\n</body></html>\n"
    )
    write_bytes(folder / INDEX_FILE, page.encode())
