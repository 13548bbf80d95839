"""The planning input: berry instances with ripeness and (completed) clouds, camera frame.

Two layouts are read (docs/plan.md):

- a scene file (``scene.json``): ``{"instances": [{"id": 1, "label": "ripe", "cloud": "001.ply",
  "completed": "001_completed.ply"}], "camera_to_base": [[...4x4...]], "scene_cloud": "rest.ply"}``;
  ``completed``, ``camera_to_base`` and ``scene_cloud`` are optional;
- the segment stage's ``<frame>/instances.json`` (each instance's cloud under ``file``).

Paths are relative to the file's folder. When an instance has a ``completed`` cloud the planner
uses it; otherwise its (partial) ``cloud``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stbtools.errors import InputError
from stbtools.io.clouds import read_cloud
from stbtools.io.paths import referenced
from stbtools.plan.robot import DEFAULT_CAMERA_TO_BASE, check_transform
from stbtools.types import RIPENESS

SCENE_FILES = ("scene.json", "instances.json")


@dataclass(frozen=True, eq=False)
class Berry:
    """One berry for planning: ``points`` (n, 3) float64 metres, camera frame."""

    id: int
    label: str
    points: np.ndarray


@dataclass(frozen=True, eq=False)
class Scene:
    """Berries, the camera-to-base transform (4, 4), and other obstacle points (m, 3) (camera
    frame; may be empty); ``path`` is the file they were read from."""

    berries: list[Berry]
    camera_to_base: np.ndarray
    rest: np.ndarray
    path: Path | None = None


def scene_file(path: str | Path) -> Path:
    """The scene file a path names: the file itself, or ``scene.json``/``instances.json`` in it."""
    path = Path(path)
    if path.is_dir():
        for name in SCENE_FILES:
            if (path / name).is_file():
                return path / name
        raise InputError(f"no {' or '.join(SCENE_FILES)} in the folder", path)
    if not path.exists():
        raise InputError("no such file", path)
    return path


def read_scene(path: str | Path) -> Scene:
    """Read a scene file or a folder holding one; every problem is an :class:`InputError` naming
    the file."""
    path = scene_file(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read: {exc}", path) from None
    except json.JSONDecodeError as exc:
        raise InputError(f"malformed JSON: {exc.msg} at line {exc.lineno}", path) from None
    if not isinstance(doc, dict) or not isinstance(doc.get("instances"), list):
        raise InputError("not a scene: expected an object with an 'instances' list", path)
    berries, seen = [], set()
    for n, item in enumerate(doc["instances"]):
        berries.append(_berry(item, n, path))
        if berries[-1].id in seen:
            raise InputError(f"instance id {berries[-1].id} appears twice", path)
        seen.add(berries[-1].id)
    transform = check_transform(doc["camera_to_base"], path) if "camera_to_base" in doc else DEFAULT_CAMERA_TO_BASE
    rest = np.empty((0, 3))
    if doc.get("scene_cloud"):
        rest = read_cloud(referenced(path, doc["scene_cloud"], "scene_cloud")).points
    return Scene(berries, transform, rest, path)


def scene_sources(path: Path) -> tuple[Path, ...]:
    """The cloud files a scene file lists, as far as it can be read (hashed with it for resume;
    a broken file is reported when it is read as a scene)."""
    try:
        doc = json.loads(path.read_text())
        items = [i for i in doc["instances"] if isinstance(i, dict)]
        names = [i.get("completed") or i.get("cloud") or i.get("file") for i in items]
        return tuple(referenced(path, name) for name in names)
    except (OSError, UnicodeDecodeError, ValueError, RecursionError, KeyError, TypeError, InputError):
        return ()


def _berry(item, n: int, path: Path) -> Berry:
    if not isinstance(item, dict):
        raise InputError(f"instance {n} is not an object", path)
    missing = [k for k in ("id", "label") if k not in item]
    cloud = item.get("completed") or item.get("cloud") or item.get("file")
    if missing or not cloud:
        missing += [] if cloud else ["cloud"]
        raise InputError(f"instance {n} has no {', '.join(missing)}", path)
    if item["label"] not in RIPENESS:
        raise InputError(f"instance {n} has label {item['label']!r}; expected one of {', '.join(RIPENESS)}", path)
    if not isinstance(item["id"], int) or isinstance(item["id"], bool):
        raise InputError(f"instance {n} has id {item['id']!r}; expected an integer", path)
    cloud_path = referenced(path, cloud, f"instance {item['id']}'s cloud")
    points = read_cloud(cloud_path).points
    if not len(points):
        raise InputError(f"instance {item['id']}'s cloud is empty", cloud_path)
    return Berry(item["id"], item["label"], points)
