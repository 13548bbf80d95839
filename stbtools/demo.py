"""The built-in demo: synthetic frames with known berries through denoise and segment, judged
against the ground truth that made them."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from stbtools.batch import Outcome
from stbtools.denoise import denoise_frames
from stbtools.errors import InputError
from stbtools.io.atomic import write_json
from stbtools.io.clouds import read_cloud
from stbtools.io.frames import CAMERA_FILE, write_camera, write_frame
from stbtools.io.images import read_image
from stbtools.io.masks import write_id_masks
from stbtools.segment import segment_frames
from stbtools.synth.ellipsoids import D435I_COLOUR_640, Ellipsoid, SyntheticFrame, berry_scene
from stbtools.types import Camera

TRUTH = "truth"


def write_synthetic_frames(folder: str | Path, count: int, seed: int, camera: Camera = D435I_COLOUR_640) -> list[SyntheticFrame]:
    """Write ``count`` seeded scenes as a frames folder, with their instance masks (``masks/``,
    instance-id PNGs as a detector would give) and their berries (``truth/<frame>.json``)."""
    folder = Path(folder)
    write_camera(folder / CAMERA_FILE, camera)
    scenes = []
    for k in range(count):
        scene = berry_scene(seed * 1000 + k, camera, frame_id=f"{k:06d}")
        write_frame(folder, scene.frame)
        labels = {i + 1: b.kind for i, b in enumerate(scene.berries) if (scene.instance_ids == i + 1).any()}
        write_id_masks(folder / "masks", scene.frame.id, scene.instance_ids, labels)
        write_json(folder / TRUTH / f"{scene.frame.id}.json", {"berries": [_berry_json(b) for b in scene.berries]})
        scenes.append(scene)
    return scenes


def _berry_json(berry: Ellipsoid) -> dict:
    return {"kind": berry.kind, "centre_m": berry.centre_m.tolist(), "semi_axes_m": berry.semi_axes_m.tolist(),
            "rotation": berry.rotation.tolist()}  # fmt: skip


def evaluate_segmentation(frames_dir: str | Path, segmented_dir: str | Path) -> list[dict]:
    """Judge segment output against the truth of synthetic frames: per berry, whether it was
    found with the right label, the share of its visible pixels kept as points, and how far its
    points lie from the true surface (mm)."""
    frames_dir, segmented_dir = Path(frames_dir), Path(segmented_dir)
    rows = []
    for truth_file in sorted((frames_dir / TRUTH).glob("*.json")):
        frame_id = truth_file.stem
        berries = json.loads(truth_file.read_text())["berries"]
        ids = read_image(frames_dir / "masks" / f"{frame_id}.png", color=False)
        index_file = segmented_dir / frame_id / "instances.json"
        if not index_file.exists():
            raise InputError("missing segment output", index_file)
        found = {i["id"]: i for i in json.loads(index_file.read_text())["instances"]}
        for k, b in enumerate(berries, start=1):
            visible = int((ids == k).sum())
            if visible == 0:
                continue
            row = {"frame": frame_id, "berry": k, "kind": b["kind"], "visible_px": visible, "found": k in found}
            if k in found:
                berry = Ellipsoid(*(np.array(b[f]) for f in ("centre_m", "semi_axes_m", "rotation")), b["kind"])
                points = read_cloud(segmented_dir / frame_id / found[k]["file"]).points
                error_mm = berry.surface_distance(points) * 1000
                row |= {"label_ok": found[k]["label"] == b["kind"], "points": len(points),
                        "kept": len(points) / visible, "max_error_mm": float(error_mm.max()),
                        "mean_error_mm": float(error_mm.mean())}  # fmt: skip
            rows.append(row)
    return rows


def run_demo(
    out: str | Path, seed: int = 0, frames: int = 3, on_outcome: Callable[[Outcome], None] = lambda o: None
) -> dict:
    """Make synthetic frames in ``out/frames``, denoise into ``out/denoised``, segment into
    ``out/segmented``, and write the comparison with the truth to ``out/summary.json``."""
    out = Path(out)
    if out.exists() and any(out.iterdir()) and not (out / "summary.json").exists():
        raise InputError("demo output folder is not empty; choose a new folder", out)
    write_synthetic_frames(out / "frames", frames, seed)
    outcomes = denoise_frames(out / "frames", out / "denoised", on_outcome=on_outcome, overwrite=True)
    outcomes += segment_frames(out / "frames", out / "segmented", on_outcome=on_outcome, overwrite=True)
    rows = evaluate_segmentation(out / "frames", out / "segmented")
    found = [r for r in rows if r["found"]]
    summary = {
        "seed": seed,
        "frames": frames,
        "berries_visible": len(rows),
        "berries_found": len(found),
        "labels_correct": sum(r["label_ok"] for r in found),
        "max_error_mm": max((r["max_error_mm"] for r in found), default=None),
        "mean_kept_fraction": float(np.mean([r["kept"] for r in found])) if found else None,
        "failed_samples": [o.sample for o in outcomes if o.status == "failed"],
        "berries": rows,
    }
    write_json(out / "summary.json", summary)
    return summary
