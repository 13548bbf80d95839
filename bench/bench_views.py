"""Several views and unknown space in grasping (issue 27), small: ``completed`` on dense trusses
seen from 1 view against 3 views fused, with unknown space free or an obstacle.

    PYTHONPATH=. python bench/bench_views.py --scenes 10 --out /tmp/bench-views

One ``synth scenes --layout cluster --berries 6 8 --views 3`` dataset (its view 0 is, byte for byte,
the ``--views 1`` scene), evaluated with one worker under each setting; prints the berry-hit rate,
the success rate and the share of hits on berries no evaluated view saw (no mask pixel).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from stbtools.io.frames import read_camera
from stbtools.io.masks import open_masks
from stbtools.io.truth import read_synth_truth
from stbtools.plan.evaluate import EvaluateConfig, evaluate_folder
from stbtools.plan.unknown import UnknownConfig
from stbtools.synth.dataset import SynthConfig, synthesize_folder
from stbtools.synth.scene import SceneConfig

SETTINGS = {"1 view": (1, "free"), "3 views, unknown free": (3, "free"), "3 views, unknown obstacle": (3, "obstacle")}


def seen_berries(data: Path, scene: str, views: int) -> set[int]:
    """Ids of the berries with a mask pixel in one of the first ``views`` views of ``scene``."""
    masks = open_masks(data / "frames" / "masks")
    camera = read_camera(data / "frames" / "camera.json")
    seen: set[int] = set()
    for frame_id, _ in read_synth_truth(data / "truth" / f"{scene}.json").views[:views]:
        seen |= {d.id for d in masks.read(frame_id, f"{frame_id}.png", (camera.height, camera.width)) if d.mask.any()}
    return seen


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    data = args.out / "scenes"
    scene = SceneConfig(layout="cluster", berries=(6, 8))
    synthesize_folder(data, SynthConfig(count=args.scenes, seed=args.seed, scene=scene, views=3))
    print(
        "| setting | attempts | hits | berry-hit rate | successes / detections | success rate | hits on never-seen berries |"
    )
    print("|---|---|---|---|---|---|---|")
    for name, (views, mode) in SETTINGS.items():
        config = EvaluateConfig(conditions="completed", views=views, unknown=UnknownConfig(unknown=mode))
        run = evaluate_folder(data, args.out / name.replace(" ", "-").replace(",", ""), config, overwrite=True)
        row = run.summary.conditions["completed"]
        unseen = 0
        for record in run.summary.per_scene:
            seen = seen_berries(data, record.scene, views)
            for attempt in record.conditions["completed"]:
                if attempt.verdict is not None and attempt.verdict.hit:
                    unseen += any(i not in seen for i in attempt.verdict.hit_ids)
        share = f"{unseen} of {row.hits}" if row.hits else "0 of 0"
        print(f"| {name} | {row.attempts} | {row.hits} | {row.rho_h} | {row.successes} / {row.detections} | "
              f"{row.rho_s} | {share} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
