"""Completion of fused partials against the number of views (issue 27): CD-L1 at the truth's size
of completed berries when 1, 2 or 3 registered views are fused before completion.

    PYTHONPATH=. python bench/bench_views_completion.py --scenes 24 --out /tmp/bench-views-completion

One ``synth scenes --layout cluster --berries 6 8 --views 3`` dataset; every frame segmented once
with its true masks (``stbtools segment``, the published defaults); each scene's first 1, 2 and 3
views fused as ``stbtools run`` fuses them (:func:`stbtools.fuse.fuse_folder`, view 0's camera
frame); every fused berry completed by each method; each completion scored against the berry's
true complete cloud (its pair's ``model_pcd_transformed``: 893 points of the true surface, view 0's
camera frame) as CD-L1 at the truth's size (``cd_l1_fps_mm``: a denser output farthest-point
sampled to 893 points first). Scored are the berries that have a pair (enough points in view 0),
the same berries at every number of views (``--weights W`` adds the learned method with other
weights; ``--only-learned`` leaves the rest out). Methods: ``learned`` (the shipped weights, their input a
seeded random 512 of the partial's points), ``template`` and ``ellipsoid`` as shipped, and two
candidate adaptations to the denser, wider fused partials: ``learned, FPS input`` (the partial
farthest-point sampled to 512 first) and ``template, scale bounded`` (``template_scale =
"bounded"``: the template fit free to scale by 0.85 to 1.15; a partial seen from one side leaves
the size open, one seen from three does not). No method is trained on these scenes, so the scenes split by parity: the even ones
(``val``) choose, the odd ones (``test``) report. Prints one Markdown table: per split, views and
method, the berries and the mean and median CD-L1 (mm).
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

from common import single_core

single_core()

from stbtools.complete import CompleteConfig, make_completer
from stbtools.fuse import FuseConfig, fuse_folder
from stbtools.geometry import farthest_point_sample
from stbtools.io.clouds import read_pair
from stbtools.io.scene import read_scene
from stbtools.io.truth import read_scene_truth
from stbtools.metrics import score_completion
from stbtools.segment import segment_folder
from stbtools.synth.dataset import SynthConfig, synthesize_folder
from stbtools.synth.scene import SceneConfig

INPUT_POINTS = 512  # the learned network's input (the published completion input size)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=24)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--weights", type=Path, help="also the learned method with these weights")
    parser.add_argument("--only-learned", action="store_true", help="leave the other methods out")
    args = parser.parse_args()
    data = args.out / "scenes"
    scene = SceneConfig(layout="cluster", berries=(6, 8))
    synthesize_folder(data, SynthConfig(count=args.scenes, seed=args.seed, scene=scene, views=3))
    segment_folder(data / "frames", args.out / "segmented")
    truths = {}  # (scene, berry) -> (split, complete cloud)
    for index, path in enumerate(sorted((data / "truth").glob("*.json"))):
        split = "test" if index % 2 else "val"
        for berry in read_scene_truth(path)["berries"]:
            if berry["pair"]:
                truths[(path.stem, berry["id"])] = (split, read_pair(data / berry["pair"]).complete)
    methods = {
        "learned": (make_completer(CompleteConfig("learned")), False),
        "learned, FPS input": (make_completer(CompleteConfig("learned")), True),
        "template": (make_completer(CompleteConfig("template")), False),
        "template, scale bounded": (make_completer(CompleteConfig("template", template_scale="bounded")), False),
        "ellipsoid": (make_completer(CompleteConfig("ellipsoid")), False),
    }
    if args.only_learned:
        methods = {"learned": methods["learned"]}
    if args.weights:
        methods[f"learned, {args.weights}"] = (
            make_completer(CompleteConfig("learned", weights=str(args.weights))),
            False,
        )
    scores: dict[tuple[str, int, str], list[float]] = {}
    for views in (1, 2, 3):
        fused = args.out / f"fused-{views}"
        fuse_folder(args.out / "segmented", fused, FuseConfig(views=views), frames=data / "frames", overwrite=True)
        partials, keys = [], []
        for scene_id, berry_id in truths:
            berry = next((b for b in read_scene(fused / scene_id).berries if b.id == berry_id and b.detected), None)
            if berry is not None:
                partials.append(berry.points)
                keys.append((scene_id, berry_id))
        for name, (completer, fps) in methods.items():
            inputs = [farthest_point_sample(p, INPUT_POINTS) for p in partials] if fps else partials
            for key, completed in zip(keys, completer.complete(inputs)):
                split, truth = truths[key]
                scores.setdefault((split, views, name), []).append(score_completion(completed, truth).cd_l1_fps_mm)
        print(f"fused {views} view(s): {len(partials)} berries", flush=True)
    print("| split | views | method | berries | CD-L1 mean (mm) | CD-L1 median (mm) |")
    print("|---|---|---|---|---|---|")
    for (split, views, name), values in sorted(scores.items(), key=lambda kv: (kv[0][0] != "val", kv[0])):
        print(f"| {split} | {views} | {name} | {len(values)} | {statistics.mean(values):.3f} | "
              f"{statistics.median(values):.3f} |")  # fmt: skip


if __name__ == "__main__":
    main()
