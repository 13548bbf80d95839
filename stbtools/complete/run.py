"""Completing a folder of partials: one PLY per sample, and metrics where ground truth exists."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from stbtools.batch import Outcome, OutputFolder, Sample, run_batch
from stbtools.complete import METHODS, make_completer
from stbtools.errors import InputError
from stbtools.io.atomic import write_json
from stbtools.io.clouds import read_cloud, read_pair, write_ply
from stbtools.metrics import DEFINITIONS, score_completion
from stbtools.types import Cloud

INPUT_SUFFIXES = (".npz", ".ply")
METRICS = "metrics.json"


def read_partial(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """The partial of a published-format .npz (with its ground truth) or of a PLY (without)."""
    if path.suffix == ".npz":
        pair = read_pair(path)
        return pair.partial, pair.complete
    return read_cloud(path).points, None


def _ground_truth(gt_dir: Path | None, stem: str) -> np.ndarray | None:
    if gt_dir is None:
        return None
    for suffix in (".npz", ".ply"):
        path = gt_dir / f"{stem}{suffix}"
        if path.exists():
            return read_pair(path).complete if suffix == ".npz" else read_cloud(path).points
    return None


def complete_folder(
    input_dir: str | Path,
    out_dir: str | Path,
    method: str = next(iter(METHODS)),
    gt_dir: str | Path | None = None,
    overwrite: bool = False,
    on_outcome: Callable[[Outcome], None] = lambda outcome: None,
    options: dict | None = None,
) -> list[Outcome]:
    """Complete every partial in ``input_dir`` into ``out_dir/<stem>.ply``; where ground truth is
    known (in the .npz, or ``gt_dir/<stem>.ply|.npz``) score it into ``<stem>.metrics.json``, and
    summarise all scored samples in ``out_dir/metrics.json``. ``options`` go to the method
    (``template=`` for template, ``weights=`` for learned); they are part of the
    settings that decide whether earlier results in ``out_dir`` can be kept."""
    input_dir = Path(input_dir)
    gt_dir = None if gt_dir is None else Path(gt_dir)
    try:
        files = sorted(p for p in input_dir.iterdir() if p.suffix.lower() in INPUT_SUFFIXES)
    except OSError as exc:
        raise InputError(f"cannot list the folder: {exc.strerror or exc}", input_dir) from None
    if not files:
        raise InputError("no partials (.npz or .ply) in the folder", input_dir)
    options = options or {}
    completer = make_completer(method, **options)
    settings = {"method": method, "gt": str(gt_dir) if gt_dir else None, **{k: str(v) for k, v in options.items()}}
    sources = [input_dir, *([gt_dir] if gt_dir else []), *(Path(v) for v in options.values())]
    output = OutputFolder(out_dir, "complete", settings, overwrite, inputs=sources, summaries=(METRICS,))

    def process(sample: Sample) -> list[str]:
        partial, truth = read_partial(sample.inputs[0])
        if truth is None:
            truth = _ground_truth(gt_dir, sample.id)
        try:
            (completed,) = completer.complete([partial])
        except InputError as exc:
            raise InputError(exc.message, sample.inputs[0]) from None
        write_ply(output.root / f"{sample.id}.ply", Cloud(completed))
        written = [f"{sample.id}.ply"]
        if truth is not None:
            scores = score_completion(completed, truth).as_dict()
            write_json(output.root / f"{sample.id}.metrics.json", {"sample": sample.id, **scores})
            written.append(f"{sample.id}.metrics.json")
        return written

    samples = [Sample(p.stem, (p,)) for p in files]
    outcomes = run_batch(samples, process, output, on_outcome)
    summarise_metrics(output.root, method)
    return outcomes


def summarise_metrics(out_dir: Path, method: str) -> dict | None:
    """Gather the per-sample metrics files into ``metrics.json`` (mean, median, p90 of each)."""
    rows = [json.loads(p.read_text()) for p in sorted(out_dir.glob("*.metrics.json"))]
    if not rows:
        return None
    # Only metrics every sample has: samples kept from an earlier release may lack newer ones.
    keys = [k for k in rows[0] if k != "sample" and not k.startswith("n_") and all(k in r for r in rows)]
    summary = {k: {"mean": float(np.mean([r[k] for r in rows])), "median": float(np.median([r[k] for r in rows])),
                   "p90": float(np.percentile([r[k] for r in rows], 90))} for k in keys}  # fmt: skip
    report = {"method": method, "samples": len(rows), "summary": summary, "definitions": DEFINITIONS, "per_sample": rows}
    write_json(out_dir / METRICS, report)
    return report
