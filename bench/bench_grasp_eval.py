"""Grasp evaluation in the synthetic world: ``synth scenes`` of the dense cluster layout with leaves,
then ``plan evaluate`` under every condition, judged on the true meshes.

Prints, per condition, detections, reachable (a long search on the true geometry, independent of
the planner, with the clean successes it missed as witnesses; those it found apart), attempts,
successes and clean successes (no berry hit), berry hits, leaf or stem contacts, rho_a, rho_s,
rho_h, the failures by cause and the median planning time per attempt (each worker pinned to one
core), the first picks' successes (the berry each scene's target rule picks first) and the berry
hits split by whether the hit berry was in the planner's map at all (a berry no camera pixel
measured is in none); then the issue's comparisons (each completed condition against the better
partial variant, oracle successes against the reachable detections, no clean success outside the
reachable set) with PASS/FAIL (completed_sigma's as information). ``--rerun N`` evaluates the
first N scenes again with one worker and compares every output file with the first run's: byte for
byte (the timings are in the batch log, not in the result files). Exit status 1
if a target is missed or a rerun differs.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

ROW = ("detections", "reachable", "reachable_by_search", "attempts", "successes", "clean_successes", "hits",
       "leaf_stem_contacts", "rho_a", "rho_s", "rho_s_clean", "rho_h", "success_of_reachable",
       "first_pick_successes", "first_picks")  # fmt: skip


def planning_ms(out: Path) -> dict[str, list[float]]:
    """Each condition's planning times per attempt, ms, from the batch log (results hold no timings)."""
    from stbtools.io.batchlog import LOG, read_batch_log

    times: dict[str, list[float]] = {}
    for record in read_batch_log(out / LOG).latest().values():
        for key, seconds in record.timings.items():
            if key.endswith("/plan_s"):
                times.setdefault(key.split("/")[0], []).append(1000 * seconds)
    return times


def hits_by_map(out: Path, condition: str) -> tuple[int, int]:
    """(hit attempts whose every hit berry was in the planner's map, hit attempts with one that was
    not) of one condition, from the per-scene records and each attempt's plan.json."""
    mapped = unmapped = 0
    for record in sorted(out.glob("[0-9]*.json")):
        for attempt in json.loads(record.read_text())["conditions"].get(condition, []):
            if attempt.get("hit"):
                plan = json.loads(
                    (out / record.stem / condition / f"{attempt['target_id']:03d}" / "plan.json").read_text()
                )
                known = set(plan["obstacles"]["berry_ids"])
                mapped += all(i in known for i in attempt["hit_ids"])
                unmapped += not all(i in known for i in attempt["hit_ids"])
    return mapped, unmapped


def compare(a: Path, b: Path, scenes: list[str]) -> tuple[int, list[str]]:
    """(byte-identical files, files that differ) of the scenes' outputs."""
    same, differ = 0, []
    for scene in scenes:
        for path in [a / f"{scene}.json", *sorted((a / scene).rglob("*"))]:
            if not path.is_file():
                continue
            other = b / path.relative_to(a)
            if other.exists() and path.read_bytes() == other.read_bytes():
                same += 1
            else:
                differ.append(str(path.relative_to(a)))
    return same, differ


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument(
        "--rerun", type=int, default=0, help="re-evaluate the first N scenes with one worker and compare"
    )
    parser.add_argument("--out", type=Path, default=Path("/tmp/bench-grasp-eval"))
    parser.add_argument("--berries", type=int, nargs=2, default=(6, 8))
    parser.add_argument("--gap-m", type=float, nargs=2, default=(0.002, 0.012))
    args = parser.parse_args()
    from stbtools.batch import ExecutionConfig, execution
    from stbtools.plan.evaluate import EvaluateConfig, evaluate_folder
    from stbtools.synth.dataset import SynthConfig, synthesize_folder
    from stbtools.synth.scene import SceneConfig

    scenes, out = args.out / "scenes", args.out / "eval"
    synth = SynthConfig(count=args.scenes, seed=args.seed,
                        scene=SceneConfig(layout="cluster", berries=tuple(args.berries), cluster_gap_m=tuple(args.gap_m)))  # fmt: skip
    start = time.perf_counter()
    with execution(ExecutionConfig(workers=args.workers)):
        synthesize_folder(scenes, synth)
        print(f"synth scenes: {args.scenes} scenes in {time.perf_counter() - start:.0f} s")
        start = time.perf_counter()
        outcomes = evaluate_folder(scenes, out, EvaluateConfig()).outcomes
    print(f"evaluate: {sum(o.status != 'failed' for o in outcomes)} scenes in {time.perf_counter() - start:.0f} s "
          f"with {args.workers} workers; failed: {[(o.sample, o.message) for o in outcomes if o.status == 'failed']}")  # fmt: skip
    summary = json.loads((out / "summary.json").read_text())
    rows = summary["conditions"]
    times = planning_ms(out)
    print("| condition | " + " | ".join(ROW) + " | plan_ms_median | plan_total_s |")
    print("|---" * (len(ROW) + 3) + "|")
    for name, row in rows.items():
        spent = times.get(name, [])
        timing = f"{statistics.median(spent):.1f} | {sum(spent) / 1000:.1f}" if spent else "- | -"
        print(f"| {name} | " + " | ".join(str(row[k]) for k in ROW) + f" | {timing} |")
    print("failures by cause:")
    for name, row in rows.items():
        print(f"  {name}: " + ", ".join(f"{k} {v}" for k, v in row["failures"].items() if v))
    print("berry hits (attempts) by whether the hit berries were in the planner's map:")
    for name in rows:
        mapped, unmapped = hits_by_map(out, name)
        print(f"  {name}: {mapped} on berries in the map, {unmapped} on a berry in no map")
    comparison = summary["comparison"]
    print("comparison:", json.dumps(comparison))
    better = comparison.get("better_partial", "partial_centred")
    for name in ("completed_sigma",):
        if f"{name}_rho_s" in comparison:
            ratio = comparison.get(f"hit_rate_ratio_{name}_over_{better}")
            print(f"info: {name} hit rate / {better}'s {ratio}; succeeds at least as often as {better}: "
                  f"{comparison.get(f'{name}_succeeds_at_least_as_often')}")  # fmt: skip
    checks = {
        f"completed hits at most a third as often as the better partial variant ({better})": (comparison.get(f"hit_rate_ratio_completed_over_{better}") or 0) <= 1 / 3,
        "completed succeeds at least as often as the better partial variant": comparison.get("completed_succeeds_at_least_as_often"),
        "oracle succeeds on >= 85 % of the reachable": (rows["oracle"]["success_of_reachable"] or 0) >= 0.85,
        "no clean success outside the reachable set": all(r["clean_successes"] == r["clean_successes_of_reachable"] for r in rows.values()),
        "median planning time per attempt <= 100 ms": all(statistics.median(t) <= 100 for t in times.values() if t),
    }  # fmt: skip
    for text, ok in checks.items():
        print(f"{'PASS' if ok else 'FAIL'}: {text}")
    ok = all(checks.values())
    if args.rerun:
        names = sorted(p.stem for p in (scenes / "truth").glob("*.json"))[: args.rerun]
        subset = args.out / "rerun-scenes"
        shutil.rmtree(subset, ignore_errors=True)
        for folder in ("truth", "scenes", "frames/depth", "frames/masks", "frames/rgb"):
            (subset / folder).mkdir(parents=True, exist_ok=True)
        shutil.copy(scenes / "frames" / "camera.json", subset / "frames" / "camera.json")
        for name in names:
            for file in [
                *scenes.glob(f"truth/{name}.json"),
                *scenes.glob(f"scenes/{name}.*"),
                *scenes.glob(f"frames/*/{name}.*"),
            ]:
                shutil.copy(file, subset / file.relative_to(scenes))
        again = args.out / "rerun"
        shutil.rmtree(again, ignore_errors=True)
        with execution(ExecutionConfig(workers=1)):
            evaluate_folder(subset, again, replace(EvaluateConfig()))
        same, differ = compare(out, again, names)
        print(
            f"rerun of {len(names)} scenes with 1 worker: {same} files byte-identical, {len(differ)} differ {differ[:5]}"
        )
        ok &= not differ
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
