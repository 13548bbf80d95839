"""Reviewing labels by eye: the interactive review page of ``annotate check`` and
``stbtools annotate apply``, which writes the reviewer's decisions back as corrected pairs.

The page (``OUT/review.html``) is one self-contained HTML file (plotly.js inside it, nothing fetched
from a network). For each sample it lists the flags and their numbers; the 3-D view (rotate, zoom)
shows the partial, the template at the label's pose and at the fitted pose (the label refined
against the partial by trimmed ICP). The reviewer marks each sample *accept*, *reject* or *fitted*
(use the fitted pose) and exports the decisions as ``decisions.json``::

    {"tool": "stbtools", "kind": "label-decisions",
     "decisions": [{"sample": "p1", "decision": "fitted", "fitted_transform": [[...4x4...]]}, ...]}

``fitted_transform`` maps the label's ground truth onto the fitted one (camera frame, metres).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from stbtools.align import AlignConfig, align_template, make_template
from stbtools.batch import Outcome, OutputFolder, Sample, run_batch
from stbtools.config import check_config, to_dict
from stbtools.errors import InputError
from stbtools.geometry import transform_points
from stbtools.io.atomic import write_bytes
from stbtools.io.clouds import CompletionPair, read_partial, write_pair
from stbtools.io.documents import CHANGES_FILE, Change, Changes, QARecord, read_decisions, write_changes
from stbtools.io.paths import input_files
from stbtools.optional import require
from stbtools.stage import StageRun

REVIEW_PAGE = "review.html"


def refit(pair: CompletionPair, source: str | Path | None = None) -> np.ndarray:
    """(4, 4) correction taking the label's ground truth onto the pose that fits the partial
    best near it: trimmed two-way ICP of the ground truth's own shape, started at the label.
    The shape is refined about its own centre (about the camera a small turn would swing it)."""
    if pair.complete is None:
        raise InputError("no ground truth ('model_pcd_transformed') to refit", source)
    centre = pair.complete.mean(axis=0)
    start = np.eye(4)
    start[:3, 3] = centre
    shape = make_template(pair.complete - centre, source=source)
    fitted = align_template(pair.partial, shape, AlignConfig(), init=start, source=source).transform
    return fitted @ np.linalg.inv(start)


def write_review_page(path: Path, records: list[QARecord], pairs: dict[str, CompletionPair]) -> None:
    """The review page of ``records`` (``annotate check``'s, with ``fitted_transform``) and
    their ``pairs`` by sample (see the module docstring)."""
    plotly = require("plotly", "report")
    from stbtools.report.write import environment

    samples = []
    for record in sorted(records, key=lambda r: not r.flagged):  # flagged first, as on qa.html
        pair = pairs.get(record.sample)
        entry: dict = {key: getattr(record, key) for key in ("sample", "flagged", "reasons", "partial_to_gt_mean_m",
                                                  "near_fraction", "free_space_violation", "fitted_shift_mm")}  # fmt: skip
        entry |= {"clouds": None, "fitted_transform": None}  # a sample that failed its check has neither
        if pair is not None and pair.complete is not None and record.fitted_transform is not None:
            centre = pair.complete.mean(axis=0)
            fitted = transform_points(np.asarray(record.fitted_transform), pair.complete)
            entry["clouds"] = {name: np.round(1e3 * (cloud - centre), 1).tolist()
                               for name, cloud in (("partial", pair.partial), ("label", pair.complete),
                                                   ("fitted", fitted))}  # fmt: skip
            entry["fitted_transform"] = record.fitted_transform
        samples.append(entry)
    page = (
        environment().get_template("review3d.html.j2").render(samples=samples, plotly_js=plotly.offline.get_plotlyjs())
    )
    write_bytes(path, page.encode())


@dataclass(frozen=True)
class ApplyConfig:
    """The `annotate apply` stage: the reviewer's decisions, and what happens to samples without one."""

    decisions: str
    """The decisions exported from the review page (decisions.json)."""
    undecided: Literal["keep", "drop"] = "keep"
    """Samples without a decision: keep them as they are, or leave them out."""

    def __post_init__(self) -> None:
        check_config(self)


def apply_folder(
    src: str | Path,
    out: str | Path,
    config: ApplyConfig,
    *,
    overwrite: bool = False,
    on_outcome: Callable[[Outcome], None] | None = None,
) -> StageRun[Changes]:
    """Write the pairs of ``src`` as the reviewer decided: *accept* copies a pair, *fitted* moves
    its ground truth to the fitted pose (``transform_gt`` with it), *reject* leaves it out.
    ``OUT/changes.json`` logs each sample's decision and how far its ground truth moved (mm)."""
    decisions_file = Path(config.decisions)
    decisions = {d.sample: d for d in read_decisions(decisions_file).decisions}
    files = input_files(src, (".npz",), "completion pairs (.npz)")
    output = OutputFolder(out, "annotate-apply", to_dict(config), overwrite, inputs=(Path(src), decisions_file),
                          summaries=(CHANGES_FILE,))  # fmt: skip

    def decision_of(sample: str) -> str:
        default = "accept" if config.undecided == "keep" else "reject"
        return decisions[sample].decision if sample in decisions else default

    def process(sample: Sample) -> list[str]:
        if decision_of(sample.id) == "reject":
            return []
        pair = read_partial(sample.inputs[0])
        if decision_of(sample.id) == "fitted" and pair.complete is not None:
            correction = np.asarray(decisions[sample.id].fitted_transform, np.float64)
            moved = pair.transform if pair.transform is None else correction @ pair.transform
            pair = CompletionPair(pair.partial, transform_points(correction, pair.complete), moved)
        write_pair(output.root / f"{sample.id}.npz", pair)
        return [f"{sample.id}.npz"]

    outcomes = run_batch([Sample(p.stem, (p,)) for p in files], process, output, on_outcome)
    paths = {p.stem: p for p in files}
    changes = []
    for outcome in outcomes:
        decision, moved = decision_of(outcome.sample), None
        if decision == "fitted" and outcome.status == "done":
            before, after = (
                read_partial(paths[outcome.sample]).complete,
                read_partial(output.root / f"{outcome.sample}.npz").complete,
            )
            if before is not None and after is not None:
                moved = round(1e3 * float(np.linalg.norm(after - before, axis=1).mean()), 3)
        changes.append(Change(outcome.sample, decision, outcome.sample in decisions, moved))
    summary = Changes(str(decisions_file), changes)
    write_changes(output.root / CHANGES_FILE, summary)
    return StageRun(outcomes, summary)
