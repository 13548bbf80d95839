"""The whole method on captured frames: ``stbtools run FRAMES OUT`` (denoise, segment, complete,
plan), with one TOML file configuring every stage.

Layout of ``OUT``::

    config.toml                 the full configuration used (every field, defaults filled in)
    denoised/<frame>.ply        scene clouds (the denoise stage)
    segmented/<frame>/          one PLY per berry and instances.json (the segment stage)
    completed/<frame>/          one completed PLY per berry and scene.json (the plan stage's input)
    plans/<frame>/              plan.json and occupancy.npz
    summary.json                per frame: berries, target, whether a trajectory was found

The configuration file has one table per stage, named as in :data:`SECTIONS`; a missing table or
key takes the published default. An unknown table or key, or a value of the wrong type, raises
:class:`~stbtools.errors.ConfigError` naming ``table.key`` and the type expected.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
import typing
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from stbtools.batch import Outcome, OutputFolder, Sample, run_batch
from stbtools.colour_segment import ColourSegmentConfig
from stbtools.complete import METHODS, make_completer
from stbtools.config import field_docs, to_dict
from stbtools.denoise import DenoiseConfig, denoise_frames
from stbtools.errors import ConfigError, InputError, StbError
from stbtools.io.atomic import write_bytes, write_json
from stbtools.io.clouds import write_ply
from stbtools.plan.planner import PlanConfig, make_robot, plan_scene
from stbtools.io.scene import read_scene, scene_sources
from stbtools.segment import SegmentConfig, segment_frames
from stbtools.types import Cloud


@dataclass(frozen=True)
class RunConfig:
    """Choices of the pipeline itself (table ``[run]``)."""

    masks: str = ""
    """Instance masks: a detector's output (COCO JSON, YOLO-seg folder, PNG masks), "colour" for the
    built-in colour segmenter, or empty: FRAMES/masks if it exists, else colour."""
    method: str = ""
    """Completion method (ellipsoid, mirror, learned, none, ...); empty: the first of
    stbtools.complete.METHODS that can be built here (the most accurate available)."""


SECTIONS: dict[str, type] = {
    "run": RunConfig,
    "denoise": DenoiseConfig,
    "segment": SegmentConfig,
    "colour": ColourSegmentConfig,
    "plan": PlanConfig,
}


@dataclass(frozen=True)
class PipelineConfig:
    """Every stage's config, one per table of the TOML file."""

    run: RunConfig = RunConfig()
    denoise: DenoiseConfig = DenoiseConfig()
    segment: SegmentConfig = SegmentConfig()
    colour: ColourSegmentConfig = ColourSegmentConfig()
    plan: PlanConfig = PlanConfig()


# --- reading and writing the TOML file -----------------------------------------------------------


def _type_name(hint) -> str:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin is tuple:
        return f"a list of {len(args)} {_type_name(args[0])}s" if len(set(args)) == 1 else "a list"
    return {bool: "boolean", int: "integer", float: "float", str: "string"}[hint]


def _coerce(value, hint, key: str, path: Path | None):
    """``value`` from TOML as the field's type, or ConfigError naming ``key`` and the type."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    ok = False
    if origin is typing.Literal:
        ok = value in args
    elif origin is tuple:
        if isinstance(value, list) and len(value) == len(args):
            return tuple(_coerce(v, a, key, path) for v, a in zip(value, args))
    elif hint is bool:
        ok = isinstance(value, bool)
    elif hint is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif hint is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    elif hint is str:
        ok = isinstance(value, str)
    if not ok:
        raise ConfigError(f"{key}: expected {_type_name(hint)}, got {type(value).__name__} {value!r}", path)
    return value


def parse_config(doc: dict, path: Path | None = None) -> PipelineConfig:
    """A :class:`PipelineConfig` from a parsed TOML document (tables as in :data:`SECTIONS`)."""
    sections = {}
    for name, table in doc.items():
        if name not in SECTIONS:
            raise ConfigError(f"[{name}]: unknown table (known: {', '.join(SECTIONS)})", path)
        if not isinstance(table, dict):
            raise ConfigError(f"{name}: expected a table [{name}], got {type(table).__name__}", path)
        cls = SECTIONS[name]
        hints = typing.get_type_hints(cls)
        values = {}
        for key, value in table.items():
            if key not in hints:
                raise ConfigError(f"{name}.{key}: unknown key (known: {', '.join(hints)})", path)
            values[key] = _coerce(value, hints[key], f"{name}.{key}", path)
        try:
            sections[name] = cls(**values)
        except ConfigError as exc:
            raise ConfigError(f"[{name}]: {exc.message}", path) from None
    return PipelineConfig(**sections)


def read_config(path: str | Path | None) -> PipelineConfig:
    """Read a pipeline TOML file (None: every default)."""
    if path is None:
        return PipelineConfig()
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise InputError("no such config file", path) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read the config file: {exc}", path) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"not valid TOML: {exc}", path) from None
    return parse_config(doc, path)


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return json.dumps(value) if isinstance(value, str) else repr(value)


def config_toml(config: PipelineConfig = PipelineConfig()) -> str:
    """The TOML text of ``config``, every field with its documentation as a comment (what
    ``stbtools run --write-config`` prints, and what a run saves as ``OUT/config.toml``)."""
    lines = ["# stbtools run: one table per stage; a missing key takes the published default.", ""]
    for name, cls in SECTIONS.items():
        section = getattr(config, name)
        lines += [f"# {cls.__doc__.splitlines()[0]}", f"[{name}]"]
        docs = field_docs(cls)
        for field in dataclasses.fields(cls):
            lines.append(f"# {docs.get(field.name, '')}")
            lines.append(f"{field.name} = {_toml_value(getattr(section, field.name))}")
        lines.append("")
    return "\n".join(lines)


def default_method() -> str:
    """The first completion method in :data:`stbtools.complete.METHODS` that can be built here
    (the learned one needs trained weights and torch)."""
    for name in METHODS:
        try:
            make_completer(name)
        except (StbError, ImportError):
            continue
        return name
    raise ConfigError("no completion method can be built")


# --- the stages after segmentation ---------------------------------------------------------------


def complete_segmented(segmented: Path, out: Path, method: str, overwrite: bool = False,
                       on_outcome: Callable[[Outcome], None] = lambda o: None) -> list[Outcome]:  # fmt: skip
    """Complete every berry of a segment output folder into ``out/<frame>/``: per berry its partial
    (``<berry>.partial.ply``) and completed cloud (``<berry>.ply``), and ``scene.json`` listing
    both (the plan stage's input; the folder is self-contained). A frame without berries gets a
    scene.json listing none."""
    index_files = sorted(segmented.glob("*/instances.json"))
    completer = make_completer(method)
    output = OutputFolder(out, "complete-frames", {"method": method}, overwrite, inputs=(segmented,))

    def process(sample: Sample) -> list[str]:
        scene = read_scene(sample.inputs[0])
        completed = completer.complete([b.points for b in scene.berries]) if scene.berries else []
        records, written = [], []
        for berry, cloud in zip(scene.berries, completed):
            name = f"{berry.id:03d}_{berry.label}"
            write_ply(output.root / sample.id / f"{name}.partial.ply", Cloud(berry.points))
            write_ply(output.root / sample.id / f"{name}.ply", Cloud(cloud))
            written += [f"{sample.id}/{name}.partial.ply", f"{sample.id}/{name}.ply"]
            records.append({"id": berry.id, "label": berry.label, "cloud": f"{name}.partial.ply", "completed": f"{name}.ply"})
        write_json(output.root / sample.id / "scene.json", {"instances": records})
        return [*written, f"{sample.id}/scene.json"]

    samples = [Sample(f.parent.name, (f, *scene_sources(f))) for f in index_files]
    return run_batch(samples, process, output, on_outcome)


def plan_frames(completed: Path, out: Path, config: PlanConfig = PlanConfig(), overwrite: bool = False,
                on_outcome: Callable[[Outcome], None] = lambda o: None) -> list[Outcome]:  # fmt: skip
    """Plan a grasp for every ``completed/<frame>/scene.json``: ``out/<frame>/plan.json`` and
    ``occupancy.npz`` (a frame without a ripe berry gets a plan.json saying so)."""
    output = OutputFolder(out, "plan", {"plan": to_dict(config)}, overwrite, inputs=(completed,))

    def process(sample: Sample) -> list[str]:
        scene = read_scene(sample.inputs[0])
        result = plan_scene(scene, config)
        result.occupancy.save(output.root / sample.id / "occupancy.npz")
        doc = result.to_dict(make_robot(scene, config)) | {"scene": str(sample.inputs[0]), "occupancy_file": "occupancy.npz"}
        write_json(output.root / sample.id / "plan.json", doc)
        return [f"{sample.id}/occupancy.npz", f"{sample.id}/plan.json"]

    files = sorted(completed.glob("*/scene.json"))
    return run_batch([Sample(f.parent.name, (f,)) for f in files], process, output, on_outcome)


def run_pipeline(
    frames: str | Path,
    out: str | Path,
    config: PipelineConfig = PipelineConfig(),
    overwrite: bool = False,
    on_outcome: Callable[[Outcome | None], None] = lambda o: None,
) -> dict:
    """Denoise, segment, complete and plan every frame of a frames folder into ``out`` (see the
    module docstring); resumes like every batch. Returns the summary written to ``summary.json``."""
    frames, out = Path(frames), Path(out)
    if not frames.is_dir():
        raise InputError("frames folder not found", frames)
    if out.exists() and any(out.iterdir()) and not (out / "config.toml").exists():
        raise InputError("output folder is not empty and is no `stbtools run` output; choose another", out)
    method = config.run.method or default_method()
    config = dataclasses.replace(config, run=dataclasses.replace(config.run, method=method))
    text = config_toml(config)
    if (out / "config.toml").exists() and not overwrite and (out / "config.toml").read_text() != text:
        raise ConfigError("holds a run made with another config; use --overwrite or another folder", out)
    write_bytes(out / "config.toml", text.encode())
    outcomes = denoise_frames(frames, out / "denoised", config.denoise, overwrite, on_outcome)
    masks = config.run.masks or None
    outcomes += segment_frames(frames, out / "segmented", config.denoise, config.segment, masks,
                               colour=config.colour, overwrite=overwrite, on_outcome=on_outcome)  # fmt: skip
    outcomes += complete_segmented(out / "segmented", out / "completed", method, overwrite, on_outcome)
    outcomes += plan_frames(out / "completed", out / "plans", config.plan, overwrite, on_outcome)
    rows = []
    for plan_file in sorted((out / "plans").glob("*/plan.json")):
        plan = json.loads(plan_file.read_text())
        scene = json.loads((out / "completed" / plan_file.parent.name / "scene.json").read_text())
        rows.append({"frame": plan_file.parent.name, "berries": len(scene["instances"]),
                     "ripe": sum(i["label"] == "ripe" for i in scene["instances"]),
                     "target_id": plan.get("target_id"), "planned": plan["status"] == "planned",
                     "reason": plan.get("reason", "")})  # fmt: skip
    summary = {"frames": str(frames.resolve()), "method": method, "planned": sum(r["planned"] for r in rows),
               "per_frame": rows, "failed": [{"sample": o.sample, "message": o.message} for o in outcomes
                                             if o.status == "failed"]}  # fmt: skip
    write_json(out / "summary.json", summary)
    return summary
