"""Reading a results folder into the numbers of a report.

Everything is recomputed from the per-sample files (``<sample>.metrics.json`` of the complete
stage, ``<scene>.json`` of ``plan evaluate``, ``batch-log.jsonl`` of every stage), never copied
from a stage's own summary, so that the report says what the files say. A part that is missing or
unreadable is listed under ``missing`` with the reason, and the rest of the report goes on.
"""

from __future__ import annotations

import hashlib
import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from stbtools import __version__
from stbtools.complete.run import FRAMES_INPUT
from stbtools.errors import InputError, StbError
from stbtools.io.batchlog import LOG, read_batch_log
from stbtools.io.clouds import CLOUD_SUFFIXES, read_pair, read_partial
from stbtools.io.coco import MASK_AP_FILE, read_mask_scores
from stbtools.io.documents import (
    DATASET_FILE,
    PLAN_FILE,
    QA_FILE,
    SAMPLE_METRICS_SUFFIX,
    SUMMARY_FILE,
    Attempt,
    as_json_value,
    read_plan,
    read_qa,
    read_sample_metrics,
    read_scene_evaluation,
    read_synth_dataset,
)
from stbtools.io.manifest import MANIFEST, Manifest, read_manifest
from stbtools.metrics import DEFINITIONS, spearman

# The completion metrics a report shows, with their labels; F-scores are shares, shown in %.
CD_KEY = "cd_l1_mm"
FPS_KEY = "cd_l1_fps_mm"  # CD-L1 at the ground truth's size: comparable across methods and with papers
FSCORE_KEYS = ("fscore_1mm", "fscore_2mm", "fscore_5mm")
SCORE_KEYS = (FPS_KEY, *FSCORE_KEYS)  # reported beside CD-L1 for every sample and method
COVERAGE_LEVELS = (50, 80, 95)  # the nominal levels of the completions' uncertainty bounds, %
SIGMA_KEYS = ("sigma_mean_mm", *(f"coverage_{level}" for level in COVERAGE_LEVELS))
RANKED = 3  # best and worst samples rendered per method
# Translated copies of one berry (the published labels were saved three times, shifted) are the
# same points once centred; rounded to this grid, float noise of the shift does not tell them apart.
BERRY_GRID_M = 1e-6

D = TypeVar("D")


class Problems:
    """The parts of a results folder that are missing or unreadable, relative to its root."""

    def __init__(self, root: Path):
        self.root = root
        self.items: list[dict] = []

    def add(self, path: Path, problem: str) -> None:
        self.items.append({"path": _relative(path, self.root), "problem": problem})

    def read(self, reader: Callable[[Path], D], path: Path) -> D | None:
        """``reader(path)``, or None with the problem recorded (missing, or the reader's InputError:
        the file, or the field, that is malformed), so that the rest of the report goes on."""
        if not path.exists():
            self.add(path, "missing")
            return None
        try:
            return reader(path)
        except InputError as exc:
            self.add(path, f"unreadable: {exc.message}")
        return None


def _number(value: object) -> float | None:
    """A finite number as a float, else None (a hand-edited or foreign file holds anything)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return None
    return float(value)


def _text(value: object, default: str = "") -> str:
    return value if isinstance(value, str) else default


def _manifest_view(manifest: Manifest) -> dict:
    """The fields of a manifest the report shows."""
    return {
        "stage": manifest.stage,
        "version": manifest.version or None,
        "command": " ".join(manifest.command),
        "config": dict(manifest.config),
    }


def _relative(path: Path, root: Path) -> str:
    try:
        return str(path.relative_to(root)) or "."
    except ValueError:
        return str(path)


def stage_folders(root: Path, problems: Problems) -> list[tuple[Path, Manifest]]:
    """Every folder under ``root`` (itself included) holding a readable stbtools manifest."""
    folders = []
    for manifest_path in sorted(root.rglob(MANIFEST)):
        manifest = problems.read(read_manifest, manifest_path)
        if manifest is not None and manifest.tool == "stbtools":
            folders.append((manifest_path.parent, manifest))
        elif manifest is not None:
            problems.add(manifest_path, "not an stbtools manifest")
    return folders


def batch_records(folder: Path, problems: Problems) -> list[dict]:
    """The last record of each sample in ``folder/batch-log.jsonl``; outputs a done record lists
    but that are not there are recorded as missing."""
    path = folder / LOG
    if not os.path.lexists(path):
        problems.add(path, "missing (the stage never finished a sample)")
        return []
    try:
        log = read_batch_log(path)
    except StbError as exc:
        problems.add(path, f"unreadable: {exc.message}")
        return []
    if log.problems:
        problems.add(path, f"{len(log.problems)} unreadable line(s)")
    records = [record.to_dict() | {"message": _text(record.message)} for record in log.latest().values()]
    for record in records:
        if record["status"] == "done":
            for out in record["outputs"]:
                if not (folder / out).exists():
                    problems.add(folder / out, f"missing (listed as written for sample '{record['sample']}')")
    return records


def statistics(values: list[float]) -> dict:
    """mean, median and 90th percentile of ``values`` (None when there are none)."""
    if not values:
        return {"mean": None, "median": None, "p90": None, "n": 0}
    array = np.asarray(values, np.float64)
    return {
        "mean": float(array.mean()),
        "median": float(np.median(array)),
        "p90": float(np.percentile(array, 90)),
        "n": len(array),
    }


def pair_sources(manifest: Manifest, pairs: Sequence[Path] = ()) -> tuple[Path, ...]:
    """Where a completion's input pairs are looked for: the folders given (``--pairs``), then
    what the complete stage read (its manifest's inputs)."""
    inputs = manifest.runs[-1].inputs if manifest.runs else ()
    return (*pairs, *(Path(i) for i in inputs))


def find_pair(sample: str, sources: Sequence[Path], partial: np.ndarray | None = None) -> Path | None:
    """The pair file ``<sample>.npz`` in the first source that holds it (a source is a folder of
    pairs, or one pair file) and, given the ``partial`` (n, 3) the sample was completed from, holds
    that partial: a pair of the same name in another folder (``train/a.npz`` beside ``test/a.npz``)
    is another sample's."""
    for source in sources:
        candidate = source if source.suffix.lower() == ".npz" else source / f"{sample}.npz"
        if candidate.stem == sample and candidate.is_file() and (partial is None or _holds(candidate, partial)):
            return candidate
    return None


def _holds(path: Path, partial: np.ndarray) -> bool:
    try:
        own = read_pair(path).partial
    except StbError:
        return False
    return own.shape == partial.shape and np.allclose(own, partial, rtol=0, atol=1e-6)  # a float32 file's rounding


def stage_partial(sample: str, manifest: Manifest) -> np.ndarray | None:
    """The partial (n, 3) that the complete stage read for ``sample`` (``<sample>.<cloud suffix>``
    in one of its inputs, or an input itself), None when it is no longer there to read."""
    for source in (Path(i) for i in (manifest.runs[-1].inputs if manifest.runs else ())):
        named = (
            [source] if source.suffix.lower() in CLOUD_SUFFIXES else [source / f"{sample}{s}" for s in CLOUD_SUFFIXES]
        )
        for candidate in (c for c in named if c.stem == sample and c.is_file()):
            try:
                return read_partial(candidate).partial
            except StbError:
                return None
    return None


def partial_keys(partial: np.ndarray) -> tuple[str, str]:
    """Two sha256 of a partial cloud: of its exact points (the same input, whatever its file is
    named), and of its points centred on their mean on a 1 um grid (the same berry, translated)."""
    points = np.ascontiguousarray(partial, np.float64)
    centred = np.round((points - points.mean(axis=0)) / BERRY_GRID_M).astype(np.int64)
    return hashlib.sha256(points.tobytes()).hexdigest(), hashlib.sha256(centred.tobytes()).hexdigest()


def _identify(rows: list[dict[str, Any]], sources: Sequence[Path], manifest: Manifest) -> None:
    """Add each row's ``pair`` (path, or None when not found) and its partial's ``partial_sha256``
    and ``berry`` keys (None without a readable pair)."""
    for row in rows:
        path = find_pair(row["sample"], sources, stage_partial(row["sample"], manifest))
        row["pair"], row["partial_sha256"], row["berry"] = (str(path) if path else None), None, None
        if path is not None:
            try:
                row["partial_sha256"], row["berry"] = partial_keys(read_pair(path).partial)
            except StbError:  # the completion stage reports a bad pair; here it is only not found
                row["pair"] = None


def best_and_worst(rows: list[dict[str, Any]], count: int = RANKED) -> tuple[list[dict], list[dict]]:
    """The ``count`` lowest and highest CD-L1, each berry once (its translated copies are one
    berry: the best of them is its best, the worst its worst) and no sample in both lists."""
    ranked = sorted(rows, key=lambda r: (r[CD_KEY], r["sample"]))

    def distinct(ordered: list[dict]) -> list[dict]:
        seen: set[str] = set()
        kept = []
        for row in ordered:
            key = row.get("berry") or row["sample"]
            if key not in seen:
                seen.add(key)
                kept.append(row)
        return kept

    best = distinct(ranked)[:count]
    taken = {r.get("berry") or r["sample"] for r in best}
    worst = [r for r in distinct(ranked[::-1]) if (r.get("berry") or r["sample"]) not in taken][:count]
    return best, worst


def completion_section(
    folder: Path, manifest: Manifest, root: Path, problems: Problems, pairs: Sequence[Path] = ()
) -> dict:
    """One completion method: per-sample scores and their statistics, the input pair of each
    sample (found in ``pairs``, else where the stage read it) with its content keys, and the best
    and worst samples."""
    rows: list[dict[str, Any]] = []
    for path in sorted(folder.glob(f"*{SAMPLE_METRICS_SUFFIX}")):
        row = problems.read(read_sample_metrics, path)
        if row is not None and _number(row.scores.get(CD_KEY)) is not None:
            scores = {key: _number(row.scores.get(key)) for key in (CD_KEY, *SCORE_KEYS, *SIGMA_KEYS)}
            rows.append({"sample": row.sample or path.name.removesuffix(SAMPLE_METRICS_SUFFIX), **scores})
        elif row is not None:
            problems.add(path, f"no '{CD_KEY}' in the metrics file")
    _identify(rows, pair_sources(manifest, pairs), manifest)
    best, worst = best_and_worst(rows)
    ids = ("sample", "pair", "partial_sha256", "berry")
    return {
        "method": _text(_manifest_view(manifest)["config"].get("method"), "?"),
        "folder": _relative(folder, root),
        "samples": len(rows),
        "berries": len({r["berry"] or r["sample"] for r in rows}),
        CD_KEY: statistics([r[CD_KEY] for r in rows]),
        **{key: statistics([r[key] for r in rows if r[key] is not None]) for key in SCORE_KEYS},
        "best": [{k: r[k] for k in (*ids, CD_KEY)} for r in best],
        "worst": [{k: r[k] for k in (*ids, CD_KEY)} for r in worst],
        "per_sample": [
            {**{k: r[k] for k in ids}, CD_KEY: r[CD_KEY], **{k: r.get(k) for k in SCORE_KEYS}} for r in rows
        ],
        "uncertainty": _uncertainty(rows),
    }


def _uncertainty(rows: list[dict[str, Any]]) -> dict | None:
    """Calibration of the completions' sigma where every sample has one: the observed coverage of
    each nominal level, the Spearman of mean sigma against CD-L1, and the per-sample pairs."""
    rows = [r for r in rows if all(r.get(k) is not None for k in SIGMA_KEYS)]
    if not rows:
        return None
    rho = spearman([r["sigma_mean_mm"] for r in rows], [r[CD_KEY] for r in rows])
    return {
        "samples": len(rows),
        "coverage": {level: float(np.mean([r[f"coverage_{level}"] for r in rows])) for level in COVERAGE_LEVELS},
        "spearman_sigma_cd_l1": rho,
        "per_sample": [{"sample": r["sample"], "sigma_mean_mm": r["sigma_mean_mm"], CD_KEY: r[CD_KEY]} for r in rows],
    }


def planning_section(folder: Path, manifest: Manifest, root: Path, problems: Problems, records: list[dict]) -> dict:
    """``plan evaluate`` results per condition: rho_a, rho_s, rho_s/rho_a, rho_h with counts, the
    clean successes (no berry hit),
    reachable share, leaf and stem contacts, failures by cause, planning times (``plan_ms_median``
    and ``plan_total_s``, from the timings of the folder's batch-log ``records``); and the attempts
    to draw (``examples``: each condition's first success and first berry hit, else its first
    planned failure, and the first hit of each cause, ``kind`` 'hit: <cause>'), found in the scenes
    the evaluation read (the manifest's inputs); with several numbers of views, ``by_views``: each
    condition's hit and success rates and hits by cause against its number of views; and, for a
    comparison of the same detections, each detection's ``outcomes`` (``<scene>/<target>``:
    success, clean) per condition and each scene's ``scene_sha256``; ``paired``: each completed
    condition against the better partial variant on the same detections (as ``evaluate``'s)."""
    from stbtools.plan.evaluate import (  # the evaluation's definitions
        HIT_CAUSES,
        compare_conditions,
        detection_outcomes,
        split_key,
        summarise_attempts,
    )

    view = _manifest_view(manifest)
    listed = view["config"].get("conditions")
    conditions = tuple(c for c in listed if isinstance(c, str)) if isinstance(listed, list) else ()
    timings = {r["sample"]: r.get("timings", {}) for r in records}
    scenes: list[dict[str, Any]] = []
    for path in sorted(folder.glob("*.json")):
        if path.name in (MANIFEST, SUMMARY_FILE):
            continue
        doc = problems.read(read_scene_evaluation, path)
        if doc is not None:
            scenes.append({"scene": path.stem, "scene_sha256": doc.scene_sha256,
                           "reachable": {k: {"by": r.by} for k, r in doc.reachable.items()},
                           "conditions": {name: [_attempt(a, timings.get(path.stem, {}), name) for a in attempts]
                                          for name, attempts in doc.conditions.items()}})  # fmt: skip
    examples = []
    for condition in conditions:
        attempts = [(s["scene"], a) for s in scenes for a in s["conditions"].get(condition, [])]
        success = next(((s, a) for s, a in attempts if a["success"]), None)
        worst = next(((s, a) for s, a in attempts if a["hit"]), None) or next(
            ((s, a) for s, a in attempts if a["planned"] and not a["success"]), None
        )
        for kind, found in (("best", success), ("worst", worst)):
            if found is not None and found[1]["target_id"] is not None:
                scene, attempt = found
                plan = folder / scene / condition / f"{attempt['target_id']:03d}" / PLAN_FILE
                examples.append({"condition": condition, "kind": kind, "scene": scene, "attempt": attempt,
                                 "plan": str(plan)})  # fmt: skip
    for cause in HIT_CAUSES:
        first = next(((c, s["scene"], a) for c in conditions for s in scenes for a in s["conditions"].get(c, [])
                      if a["hit_cause"] == cause and a["target_id"] is not None), None)  # fmt: skip
        if first is not None:
            condition, scene, attempt = first
            plan = folder / scene / condition / f"{attempt['target_id']:03d}" / PLAN_FILE
            examples.append({"condition": condition, "kind": f"hit: {cause}", "scene": scene, "attempt": attempt,
                             "plan": str(plan)})  # fmt: skip
    summary = summarise_attempts(scenes, conditions)
    for condition, row in summary.items():
        times = [
            1000 * a["plan_s"] for s in scenes for a in s["conditions"].get(condition, []) if a["plan_s"] is not None
        ]
        row["plan_ms_median"] = round(float(np.median(times)), 3) if times else None
        row["plan_total_s"] = round(sum(times) / 1000, 3)
    by_views: dict[str, dict[str, dict]] = {}
    for key, row in summary.items():
        condition, views = split_key(key)
        if views is not None:
            by_views.setdefault(condition, {})[str(views)] = {
                k: row[k] for k in ("rho_h", "rho_s", "hits", "attempts", "detections", "hits_by_cause")
            }
    inputs = manifest.runs[-1].inputs if manifest.runs else ()
    return {
        "folder": _relative(folder, root),
        "scenes": len(scenes),
        "scenes_folder": inputs[0] if inputs else None,
        "conditions": summary,
        "examples": examples,
        "by_views": by_views,
        "views_figure": None,
        "scene_sha256": {s["scene"]: s["scene_sha256"] for s in scenes},
        "outcomes": {condition: detection_outcomes(scenes, condition) for condition in summary},
        "paired": {
            k[len("paired_") :]: v for k, v in compare_conditions(summary, scenes).items() if k.startswith("paired_")
        },
    }


def _attempt(attempt: Attempt, timings: dict, condition: str) -> dict:
    """An attempt as the report reads it: the verdict's booleans (false without a verdict), the
    failure's cause, the planning time where its scene's ``timings`` (batch log) give a finite one
    and the target's id where valid."""
    verdict = attempt.verdict
    return {
        "planned": attempt.planned,
        "success": verdict is not None and verdict.success,
        "hit": verdict is not None and verdict.hit,
        "reachable": attempt.reachable,
        "plant_contact": verdict is not None and verdict.plant_contact,
        "scene_cloud_pushed": attempt.scene_cloud_pushed,
        "supports": verdict is not None and bool(verdict.supports),
        "cause": verdict.cause if verdict is not None else attempt.cause,
        "hit_cause": attempt.hit_cause,
        "plan_s": _number(timings.get(f"{condition}/{attempt.target_id:03d}/plan_s")),
        "target_id": attempt.target_id if attempt.target_id >= 0 else None,
    }


def plans_section(folder: Path, root: Path, problems: Problems) -> dict:
    """Plans of `stbtools run` / `plan`: how many frames got a trajectory, and why the others did not."""
    rows = []
    for path in sorted(folder.rglob(PLAN_FILE)):
        doc = problems.read(read_plan, path)
        if doc is not None:
            rows.append(
                {
                    "frame": _relative(path.parent, folder),
                    "status": doc.status,
                    "target_id": doc.target_id,
                    "reason": doc.reason,
                }
            )
    return {
        "folder": _relative(folder, root),
        "frames": len(rows),
        "planned": sum(r["status"] == "planned" for r in rows),
        "per_frame": rows,
    }


def dataset_section(folder: Path, root: Path, problems: Problems) -> dict | None:
    """The counts of a synthetic dataset (``dataset.json`` of ``synth scenes``)."""
    doc = problems.read(read_synth_dataset, folder / DATASET_FILE)
    if doc is None:
        return None
    seed = doc.config.get("seed")
    return {"folder": _relative(folder, root), "seed": seed if isinstance(seed, int) and not isinstance(seed, bool) else None,
            "counts": doc.counts}  # fmt: skip


def segmentation_section(folder: Path, root: Path, problems: Problems) -> dict | None:
    """Mask AP and AR of a segment run against a COCO truth (``mask-ap.json`` of ``segment --truth``)."""
    scores = problems.read(read_mask_scores, folder / MASK_AP_FILE)
    if scores is None:
        return None
    return {"folder": _relative(folder, root), **as_json_value(scores)}


def qa_section(path: Path, root: Path, problems: Problems) -> dict | None:
    """Annotation QA flags (``qa.json`` of ``annotate check``)."""
    records = problems.read(read_qa, path)
    if records is None:
        return None
    flagged = [{"sample": r.sample, "reasons": r.reasons} for r in records if r.flagged]
    return {"file": _relative(path, root), "checked": len(records), "flagged": flagged}


def assemble(results: str | Path, pairs: Sequence[str | Path] = ()) -> dict:
    """Every section of the report of ``results`` as a JSON-ready dict (see the module docstring);
    completions' input pairs are looked for in ``pairs`` first, then where each stage read them."""
    root = Path(results)
    problems = Problems(root)
    report: dict = {
        "results": str(root.resolve()),
        "stbtools_version": __version__,
        "provenance": [],
        "datasets": [],
        "completion": [],
        "planning": [],
        "plans": [],
        "segmentation": [],
        "qa": [],
        "failures": [],
        "definitions": DEFINITIONS,
    }
    if not root.is_dir():
        problems.add(root, "results folder not found")
    folders = stage_folders(root, problems) if root.is_dir() else []
    if root.is_dir() and not folders:
        problems.add(root, f"no {MANIFEST} anywhere: not a folder of stbtools results")
    for folder, manifest in folders:
        view = _manifest_view(manifest)
        stage = view["stage"]
        records = batch_records(folder, problems)
        report["provenance"].append(
            {"folder": _relative(folder, root), **view, "samples": len(records),
             "failed": sum(r.get("status") == "failed" for r in records)}
        )  # fmt: skip
        report["failures"] += [
            {"folder": _relative(folder, root), "stage": stage, "sample": r["sample"], "message": r["message"]}
            for r in records
            if r.get("status") == "failed"
        ]
        if stage == "complete" and view["config"].get("input") != FRAMES_INPUT:  # frames carry no truth
            report["completion"].append(
                completion_section(folder, manifest, root, problems, tuple(Path(p) for p in pairs))
            )
        elif stage == "plan-evaluate":
            report["planning"].append(planning_section(folder, manifest, root, problems, records))
        elif stage == "plan":
            report["plans"].append(plans_section(folder, root, problems))
        elif stage == "segment" and (folder / MASK_AP_FILE).exists():
            section = segmentation_section(folder, root, problems)
            if section:
                report["segmentation"].append(section)
        elif stage == "synth-scenes":
            section = dataset_section(folder, root, problems)
            if section:
                report["datasets"].append(section)
        if (folder / QA_FILE).exists() or stage == "annotate-check":
            section = qa_section(folder / QA_FILE, root, problems)
            if section:
                report["qa"].append(section)
    report["missing"] = problems.items
    return report


def match_samples(now: list[dict], before: list[dict]) -> tuple[list[tuple[dict, dict]], list[dict], int]:
    """Pair the samples of two completions by their input's content (``partial_sha256``), never by
    name alone: the pairs, the samples ``not_compared`` (one name, different or unknown content:
    each with its ``reason``), and how many are in one only (left out)."""
    by_hash: dict[str, dict] = {}
    for row in before:
        if row.get("partial_sha256"):
            by_hash.setdefault(row["partial_sha256"], row)
    pairs = [(row, by_hash[row["partial_sha256"]]) for row in now if row.get("partial_sha256") in by_hash]
    matched = {id(r) for pair in pairs for r in pair}
    before_names = {r["sample"]: r for r in before if id(r) not in matched}
    not_compared = []
    for row in now:
        if id(row) in matched or row["sample"] not in before_names:
            continue
        other = before_names.pop(row["sample"])
        known = row.get("partial_sha256") and other.get("partial_sha256")
        reason = "another partial cloud under the same name" if known else "its input pair was not found in both"
        not_compared.append({"sample": row["sample"], "reason": reason})
    left_out = len(now) + len(before) - 2 * len(pairs) - 2 * len(not_compared)
    return pairs, not_compared, left_out


def paired_detections(now: dict, before: dict, condition: str) -> dict:
    """A condition's detections that two planning sections share (same scene, same target; a
    scene whose files differ between them is ``not_compared_scenes``; one recorded before its hash
    was, paired by name, counts in ``unverified_scenes``), and per outcome (``success``, ``clean``:
    a success hitting no berry) how many succeeded in one run alone, with the exact McNemar
    p-value: whether the runs differ on the same detections, not only in their rates."""
    from stbtools.plan.evaluate import paired_outcomes  # the evaluation's definitions

    digests, base_digests = now.get("scene_sha256", {}), before.get("scene_sha256", {})
    outcomes, base_outcomes = now.get("outcomes", {}).get(condition, {}), before.get("outcomes", {}).get(condition, {})
    shared = [key for key in outcomes if key in base_outcomes]
    scenes = {key.rsplit("/", 1)[0] for key in shared}
    known = {s for s in scenes if digests.get(s) and base_digests.get(s)}
    other = sorted(s for s in known if digests[s] != base_digests[s])
    keys = [key for key in shared if key.rsplit("/", 1)[0] not in other]
    paired = paired_outcomes(outcomes, base_outcomes, keys, ("current_only", "baseline_only"))
    return {"detections": len(keys), "not_compared_scenes": other, "unverified_scenes": len(scenes - known), **paired}


def compare(current: dict, baseline: dict) -> dict:
    """Differences (current - baseline) of the completion metrics per method, over the samples
    both have with the same input (``shared_samples``; ``not_compared`` lists each name both have
    for different or unknown inputs; ``left_out`` counts those only one has), and of the planning
    ratios per condition with its detections paired (:func:`paired_detections`), for the methods
    and conditions both reports have."""

    def by_method(report):
        return {c["method"]: c for c in report["completion"]}

    def by_condition(report):
        return {k: (v, p) for p in report["planning"] for k, v in p["conditions"].items()}

    completion = []
    base_methods = by_method(baseline)
    for method, row in by_method(current).items():
        if method not in base_methods:
            continue
        base = base_methods[method]
        # Means over the same inputs in both: a method scored on other berries is no comparison.
        shared, not_compared, left_out = match_samples(row["per_sample"], base["per_sample"])
        entry = {"method": method, "samples": row["samples"], "baseline_samples": base["samples"],
                 "shared_samples": len(shared), "not_compared": not_compared, "left_out": left_out}  # fmt: skip
        for key in (CD_KEY, *SCORE_KEYS):
            values = [(a[key], b[key]) for a, b in shared if a.get(key) is not None and b.get(key) is not None]
            now = float(np.mean([a for a, _ in values])) if values else None
            before = float(np.mean([b for _, b in values])) if values else None
            entry[key] = {
                "current": now,
                "baseline": before,
                "delta": None if now is None or before is None else now - before,
            }
        completion.append(entry)
    planning = []
    base_conditions = by_condition(baseline)
    for condition, (row, section) in by_condition(current).items():
        if condition not in base_conditions:
            continue
        base, base_section = base_conditions[condition]
        entry = {"condition": condition, "paired": paired_detections(section, base_section, condition)}
        for key in ("rho_a", "rho_s", "rho_s_clean", "rho_s_over_rho_a", "rho_h"):
            now, before = row.get(key), base.get(key)  # a baseline from before rho_s_clean has none
            entry[key] = {
                "current": now,
                "baseline": before,
                "delta": None if now is None or before is None else now - before,
            }
        planning.append(entry)
    only = sorted(set(by_method(current)) ^ set(base_methods))
    return {"results": baseline["results"], "completion": completion, "planning": planning, "methods_in_one_only": only}
