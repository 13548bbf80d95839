"""The whole method on captured frames: ``stbtools run FRAMES OUT`` (denoise, segment, complete,
plan), with one TOML file configuring every stage. It composes the stages' folder runners and
adds nothing of its own but the summary.

Layout of ``OUT``::

    config.toml                 the full configuration used (every field, defaults filled in)
    denoised/<frame>.ply        scene clouds (the denoise stage)
    segmented/<frame>/          one PLY per berry and instances.json (the segment stage)
    completed/<frame>/          partial and completed PLY per berry and scene.json (the complete stage)
    plans/<frame>/              plan.json and occupancy.npz (the plan stage)
    summary.json                per frame: berries, target, whether a trajectory was found

The configuration file has a table per stage, ``[segment]`` (with ``[segment.denoise]`` and
``[segment.colour]``), ``[complete]`` and ``[plan]``; a missing table or key takes the published
default. An unknown table or key, or a value of the wrong type, raises
:class:`~stbtools.errors.ConfigError` naming ``table.key`` and the type expected.
"""

from __future__ import annotations

import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from stbtools.batch import Outcome
from stbtools.complete import CompleteConfig
from stbtools.complete.run import complete_folder
from stbtools.config import from_mapping, to_toml
from stbtools.denoise import denoise_folder
from stbtools.errors import ConfigError, InputError
from stbtools.io.atomic import read_json, write_bytes, write_json
from stbtools.io.masks import open_masks, parse_class_map
from stbtools.plan.planner import PlanConfig
from stbtools.plan.run import plan_folder
from stbtools.segment import SegmentConfig, segment_folder

CONFIG_FILE = "config.toml"
SUMMARY = "summary.json"


@dataclass(frozen=True)
class PipelineConfig:
    """Every stage's config, one table each in the TOML file."""

    segment: SegmentConfig = SegmentConfig()
    """Masks, denoising ([segment.denoise]), the colour segmenter ([segment.colour]) and the
    per-berry filters."""
    complete: CompleteConfig = CompleteConfig()
    """The completion method."""
    plan: PlanConfig = PlanConfig()
    """The grasp planner."""


def read_config(path: str | Path | None) -> PipelineConfig:
    """Read a pipeline TOML file (None: every default)."""
    if path is None:
        return PipelineConfig()
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise InputError("no such config file", path) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read the config file: {exc}", path) from None
    except (tomllib.TOMLDecodeError, RecursionError) as exc:
        raise ConfigError(f"not valid TOML: {exc}", path) from None
    return from_mapping(PipelineConfig, doc, path)


def config_toml(config: PipelineConfig = PipelineConfig()) -> str:
    """The TOML text of ``config``, every field with its documentation as a comment (what
    ``stbtools run --print-config`` prints, and what a run saves as ``OUT/config.toml``)."""
    return "# stbtools run: one table per stage; a missing key takes the published default.\n\n" + to_toml(config)


def run_folder(
    src: str | Path,
    out: str | Path,
    config: PipelineConfig = PipelineConfig(),
    *,
    overwrite: bool = False,
    on_outcome: Callable[[Outcome], None] | None = None,
) -> list[Outcome]:
    """Denoise, segment, complete and plan every frame of a frames folder into ``out`` (see the
    module docstring); resumes like every batch. The outcomes of every stage, in order; the
    summary is written to ``summary.json``."""
    src, out = Path(src), Path(out)
    if not src.is_dir():
        raise InputError("frames folder not found", src)
    if out.exists() and not out.is_dir():
        raise InputError("output exists and is not a folder", out)
    if out.exists() and any(out.iterdir()) and not (out / CONFIG_FILE).exists():
        raise InputError("output folder is not empty and is no `stbtools run` output; choose another", out)
    if config.segment.masks not in ("auto", "colour"):  # a bad mask source fails before any stage runs
        open_masks(config.segment.masks, parse_class_map(config.segment.class_map))
    for path in config.complete.sources():  # and so does a missing weights or template file
        if not path.exists():
            raise InputError("no such file", path)
    config.complete.check_installed()
    text = config_toml(config)
    if (out / CONFIG_FILE).exists() and not overwrite and (out / CONFIG_FILE).read_text() != text:
        raise ConfigError("holds a run made with another config; use --overwrite or another folder", out)
    write_bytes(out / CONFIG_FILE, text.encode())
    outcomes = denoise_folder(src, out / "denoised", config.segment.denoise, overwrite=overwrite, on_outcome=on_outcome)
    outcomes += segment_folder(src, out / "segmented", config.segment, overwrite=overwrite, on_outcome=on_outcome)
    outcomes += complete_folder(
        out / "segmented", out / "completed", config.complete, overwrite=overwrite, on_outcome=on_outcome
    )
    outcomes += plan_folder(out / "completed", out / "plans", config.plan, overwrite=overwrite, on_outcome=on_outcome)
    segmented = read_json(out / "segmented" / "manifest.json")["config"]["masks"]
    rows = []
    for plan in read_json(out / "plans" / "summary.json")["per_frame"]:
        scene = read_json(out / "completed" / plan["frame"] / "scene.json")
        rows.append(
            {
                "frame": plan["frame"],
                "berries": len(scene["instances"]),
                "ripe": sum(i["label"] == "ripe" for i in scene["instances"]),
                "target_id": plan["target_id"],
                "planned": plan["status"] == "planned",
                "reason": plan["reason"],
            }
        )
    write_json(
        out / SUMMARY,
        {
            "frames": str(src.resolve()),
            "masks": segmented,
            "method": config.complete.method,
            "planned": sum(r["planned"] for r in rows),
            "per_frame": rows,
            "failed": [{"sample": o.sample, "message": o.message} for o in outcomes if o.status == "failed"],
        },
    )
    return outcomes
