"""Planning speed per scene on one core: map, grasp, IK and path, with collision-check counts.

Scenes are the dense clusters of ``stbtools.synth.ellipsoid_scenes.cluster_scene`` with oracle (full
surface) clouds; the planner picks the nearest ripe berry as ``stbtools plan`` does. The issue's
target is a median of at most 100 ms per scene; the baseline in the same run is the same planner
with the coarse occupancy MoveIt uses for this arm (25 mm voxels, its tight tiers too), to show what
the fine map costs. ``--eval-scenes DIR`` (a ``synth scenes`` output) adds the median planning time
per attempt of every evaluation condition on the first ``--eval-count`` of its scenes, on the same
core, one condition after another (the evaluation's own workload).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import single_core


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-scenes", type=Path, default=None, help="a synth scenes output to time per condition")
    parser.add_argument("--eval-count", type=int, default=10)
    args = parser.parse_args()
    single_core()
    import numpy as np

    from stbtools.plan.evaluate import condition_scene
    from stbtools.plan.planner import PlanConfig, make_robot, plan_scene
    from stbtools.plan.world import Capture, cluster_world
    from stbtools.synth.ellipsoid_scenes import cluster_scene

    rows = {}
    fine = f"stbtools {PlanConfig().voxel_size_m * 1000:g} mm"
    coarse = PlanConfig(voxel_size_m=0.025, tight_voxel_size_m=0.025)
    for name, config in ((fine, PlanConfig()), ("baseline 25 mm", coarse)):
        times, checks, check_s, planned, steps = [], 0, 0.0, 0, {}
        for k in range(args.scenes):
            truth = cluster_scene(args.seed + k)
            scene = condition_scene(cluster_world(truth), Capture({}, np.empty((0, 3))), "oracle")
            robot = make_robot(scene, config)
            plan_scene(scene, config, robot)  # warm-up: imports, first allocations
            start = time.perf_counter()
            result = plan_scene(scene, config, robot)
            times.append(time.perf_counter() - start)
            checks += result.checks
            check_s += result.check_s
            planned += result.trajectory is not None
            for step, seconds in result.timings_s.items():
                steps.setdefault(step, []).append(seconds)
        rows[name] = times
        print(
            f"{name}: median {statistics.median(times) * 1000:.1f} ms per scene (min {min(times) * 1000:.1f}, "
            f"max {max(times) * 1000:.1f}), {planned}/{args.scenes} planned, {checks / args.scenes:.0f} collision "
            f"checks per scene, {check_s / max(checks, 1) * 1e6:.1f} us per check"
        )
        print("   median ms per step: " + ", ".join(f"{s} {statistics.median(v) * 1000:.2f}" for s, v in steps.items()))
    median = statistics.median(rows[fine])
    ratio = median / statistics.median(rows["baseline 25 mm"])
    print(f"ratio fine / coarse map: {ratio:.2f}x")
    ok = median <= 0.100
    print(f"target median <= 100 ms per scene on one core: {'PASS' if ok else 'FAIL'} ({median * 1000:.1f} ms)")
    if args.eval_scenes is not None:
        ok &= per_condition(args.eval_scenes, args.eval_count)
    return 0 if ok else 1


def per_condition(folder: Path, count: int) -> bool:
    """Print the median planning time per attempt of each evaluation condition on the first
    ``count`` scenes of ``folder``; True when every median is within 100 ms."""
    from stbtools.complete import make_completer
    from stbtools.plan.evaluate import EvaluateConfig, completions, condition_plan, condition_scene
    from stbtools.plan.planner import make_robot, plan_scene
    from stbtools.plan.world import find_scenes, load_world, sense

    config = EvaluateConfig()
    completer = make_completer(config.complete)
    sensed = []
    for source in find_scenes(folder)[:count]:
        world = load_world(source)
        capture = sense(source, world, config.segment)
        sensed.append((world, capture, completions(world, capture, completer=completer)))
    ok = True
    for condition in config.condition_names:
        times = []
        for world, capture, completed in sensed:
            scene = condition_scene(world, capture, condition, completed)
            plan_config = condition_plan(condition, config.plan)
            robot = make_robot(scene, plan_config)
            for target in sorted(i for i in capture.visible if world.labels[i] == "ripe"):
                times.append(plan_scene(scene, plan_config, robot, target, world.supports).timings_s["total"])
        median = statistics.median(times) * 1000
        ok &= median <= 100
        print(f"{condition}: median {median:.1f} ms per attempt over {len(times)} attempts on one core")
    return ok


if __name__ == "__main__":
    raise SystemExit(main())
