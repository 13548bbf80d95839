"""Instance masks with ripe/unripe labels from a detector's output, one frame at a time.

Four layouts are recognised by :func:`open_masks`:

``coco``
    A COCO instance JSON file (``images``, ``annotations``, ``categories``); segmentations as
    polygons, uncompressed RLE or compressed RLE strings. Frames are matched by image file name.
``yolo``
    A folder of YOLO-seg ``<frame_id>.txt`` labels with normalised polygons and an optional
    trailing confidence; class names from ``classes.txt`` or ``data.yaml``/``dataset.yaml``.
``id-png``
    A folder of ``<frame_id>.png`` instance-id images (0 = background) with an optional
    ``<frame_id>.json`` sidecar giving each id's class and score.
``mask-folder``
    A folder of ``<frame_id>/`` folders holding one binary PNG per instance, named
    ``<index>_<class>[_<score>].png``.

Every malformed input raises :class:`~stbtools.errors.InputError` naming the offending file.
"""

from __future__ import annotations

import json
from abc import ABC, abstractmethod
import os
import re
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from stbtools.errors import InputError
from stbtools.io.atomic import write_json
from stbtools.io.images import read_image, write_png
from stbtools.types import RIPENESS, Instance

__all__ = ["DEFAULT_CLASS_MAP", "MaskSource", "open_masks", "parse_class_map", "write_id_masks"]

DEFAULT_CLASS_MAP: dict[str, str] = {
    "ripe": "ripe",
    "unripe": "unripe",
    "red": "ripe",
    "green": "unripe",
    "white": "unripe",
    "ripe strawberry": "ripe",
    "unripe strawberry": "unripe",
    "strawberry_ripe": "ripe",
    "strawberry_unripe": "unripe",
    "ripe_strawberry": "ripe",
    "unripe_strawberry": "unripe",
    "strawberry": "ripe",
}

_NO_MASKS = (
    "no masks found: expected a COCO .json file, YOLO-seg .txt labels, instance-id PNGs "
    "or a folder of one PNG per mask"
)
# Normalised YOLO coordinates may overshoot [0, 1] by rounding in the writer.
_YOLO_TOLERANCE = 1e-3
_MASK_NAME = re.compile(
    r"(?P<index>\d+)_(?P<cls>[A-Za-z0-9-]+)(?:_(?P<score>\d+(?:\.\d+)?))?\.png", re.IGNORECASE
)
_YOLO_NAME_FILES = ("classes.txt", "data.yaml", "dataset.yaml")


def parse_class_map(text: str) -> dict[str, str]:
    """Parse a command-line class map.

    Parameters
    ----------
    text : str
        Comma-separated ``name=ripeness`` entries, e.g. ``"red=ripe,0=unripe"``; blank for none.

    Returns
    -------
    dict[str, str]
        Lower-cased, stripped class name -> ``"ripe"`` or ``"unripe"``.

    Raises
    ------
    InputError
        (path None) on an entry without exactly one ``=``, an empty name, or a ripeness other
        than ripe/unripe.
    """
    entries: dict[str, str] = {}
    if not text.strip():
        return entries
    for entry in text.split(","):
        parts = entry.split("=")
        if len(parts) != 2 or not parts[0].strip():
            raise InputError(
                f"bad class map entry '{entry.strip()}': expected NAME=ripe or NAME=unripe"
            )
        entries[parts[0]] = parts[1]
    return _normalise_class_map(entries)


def _normalise_class_map(mapping: Mapping[str, str]) -> dict[str, str]:
    """Lower-case and strip names and ripeness values, rejecting ripeness other than ripe/unripe."""
    out: dict[str, str] = {}
    for name, ripeness in mapping.items():
        value = str(ripeness).strip().lower()
        if value not in RIPENESS:
            raise InputError(
                f"class '{name}' maps to '{ripeness}': the ripeness must be ripe or unripe"
            )
        out[str(name).strip().lower()] = value
    return out


class MaskSource(ABC):
    """An opened source of instance masks, made by :func:`open_masks`.

    Files that describe the whole source (a COCO JSON, YOLO class names) are parsed once when
    it is opened; per-frame files are read by :meth:`read`.

    Attributes
    ----------
    path : Path
        The file or folder that was opened.
    kind : str
        ``"coco"``, ``"yolo"``, ``"id-png"`` or ``"mask-folder"``.
    """

    kind: str = ""

    def __init__(self, path: Path, labels: dict[str, str], default_class: str):
        self.path = path
        self._labels = labels
        self._default_class = default_class

    def __repr__(self) -> str:
        return f"{type(self).__name__}(kind={self.kind!r}, path={str(self.path)!r})"

    def frame_names(self) -> set[str] | None:
        """Image file names (basenames) that a COCO file annotates; None for per-frame folders."""
        return None

    @abstractmethod
    def read(self, frame_id: str, rgb_name: str, shape: tuple[int, int]) -> list[Instance]:
        """The instances of one frame.

        Parameters
        ----------
        frame_id : str
            The frame's id: the stem of its per-frame files in folder layouts.
        rgb_name : str
            The frame's colour image file name, matched by basename against a COCO file.
        shape : tuple of int
            The frame's (height, width); every mask must have this size.

        Returns
        -------
        list of Instance
            Each with a (height, width) bool mask; empty when the source has nothing for the frame.

        Raises
        ------
        InputError
            Naming the offending file, on any malformed, mis-sized or unmapped mask.
        """

    def _instance(
        self, id_: int, class_name: str, score: object, mask: np.ndarray, file: Path, what: str
    ) -> Instance:
        """An Instance from a decoded (h, w) bool mask, checking it is non-empty, its class is
        mapped and its score is in [0, 1]; errors name ``file`` and ``what`` (the instance)."""
        if not mask.any():
            raise InputError(f"{what}: the mask is empty (no pixels set)", file)
        label = self._labels.get(class_name.strip().lower())
        if label is None:
            known = ", ".join(sorted(self._labels))
            raise InputError(
                f"{what}: class '{class_name}' is not in the class map (known: {known}); "
                f"map it with --class-map '{class_name}=ripe' (or =unripe)",
                file,
            )
        if not (_is_number(score) and 0.0 <= score <= 1.0):
            raise InputError(f"{what}: score {score!r} is not a number in [0, 1]", file)
        return Instance(id=id_, label=label, score=float(score), mask=mask, class_name=class_name)


class _CocoSource(MaskSource):
    kind = "coco"

    def __init__(self, path: Path, labels: dict[str, str], default_class: str):
        super().__init__(path, labels, default_class)
        data = _read_json(path)
        if isinstance(data, list):
            raise InputError(
                "this is a bare list of detections without image file names: "
                "expected a COCO object with 'images', 'annotations' and 'categories'",
                path,
            )
        self._require(data, ("images", "annotations", "categories"), "the COCO file")
        self._images: dict[object, dict] = {}
        self._by_name: dict[str, list[dict]] = {}
        for i, image in enumerate(self._list(data, "images")):
            self._require(image, ("id", "file_name", "width", "height"), f"images[{i}]")
            if image["id"] in self._images:
                raise InputError(f"images[{i}]: image id {image['id']!r} is used twice", path)
            sizes_ok = all(_is_int(image[k]) and image[k] > 0 for k in ("width", "height"))
            if not isinstance(image["file_name"], str) or not sizes_ok:
                raise InputError(
                    f"images[{i}]: needs a string file_name and positive integer width and height",
                    path,
                )
            self._images[image["id"]] = image
            self._by_name.setdefault(_basename(image["file_name"]), []).append(image)
        self._categories: dict[object, str] = {}
        for i, category in enumerate(self._list(data, "categories")):
            self._require(category, ("id", "name"), f"categories[{i}]")
            if not isinstance(category["name"], str):
                raise InputError(f"categories[{i}]: the name must be a string", path)
            self._categories[category["id"]] = category["name"]
        self._annotations: dict[object, list[tuple[str, dict]]] = {}
        for i, ann in enumerate(self._list(data, "annotations")):
            has_id = isinstance(ann, dict) and "id" in ann
            what = f"annotation {ann['id']}" if has_id else f"annotations[{i}]"
            self._require(ann, ("image_id", "category_id", "segmentation"), what)
            if ann["image_id"] not in self._images:
                raise InputError(f"{what}: image_id {ann['image_id']!r} is not in 'images'", path)
            if ann["category_id"] not in self._categories:
                raise InputError(
                    f"{what}: category_id {ann['category_id']!r} is not in 'categories'", path
                )
            self._annotations.setdefault(ann["image_id"], []).append((what, ann))

    def _require(self, obj: object, keys: Iterable[str], what: str) -> None:
        if not isinstance(obj, dict):
            raise InputError(f"{what} is not a JSON object", self.path)
        missing = [k for k in keys if k not in obj]
        if missing:
            raise InputError(f"{what} has no '{missing[0]}'", self.path)

    def _list(self, data: dict, key: str) -> list:
        if not isinstance(data[key], list):
            raise InputError(f"'{key}' is not a list", self.path)
        return data[key]

    def frame_names(self) -> set[str] | None:
        return set(self._by_name)

    def read(self, frame_id: str, rgb_name: str, shape: tuple[int, int]) -> list[Instance]:
        name = _basename(rgb_name)
        matches = self._by_name.get(name, [])
        if not matches:
            return []
        if len(matches) > 1:
            ids = ", ".join(repr(m["id"]) for m in matches)
            raise InputError(
                f"images {ids} all have the file name '{name}': cannot tell which is this frame",
                self.path,
            )
        image = matches[0]
        height, width = shape
        if (image["height"], image["width"]) != (height, width):
            raise InputError(
                f"image '{image['file_name']}' is {image['width']}x{image['height']} in the COCO file "
                f"but the frame is {width}x{height}",
                self.path,
            )
        instances = []
        for what, ann in self._annotations.get(image["id"], []):
            try:
                mask = _coco_mask(ann["segmentation"], (height, width))
            except ValueError as err:
                raise InputError(f"{what}: {err}", self.path) from None
            class_name, score = self._categories[ann["category_id"]], ann.get("score", 1.0)
            instances.append(
                self._instance(len(instances) + 1, class_name, score, mask, self.path, what)
            )
        return instances


class _YoloSource(MaskSource):
    kind = "yolo"

    def __init__(self, path: Path, labels: dict[str, str], default_class: str):
        super().__init__(path, labels, default_class)
        self._names_file, self._names = _find_yolo_names(path)

    def read(self, frame_id: str, rgb_name: str, shape: tuple[int, int]) -> list[Instance]:
        txt = self.path / f"{frame_id}.txt"
        if not txt.is_file():
            return []
        height, width = shape
        instances = []
        for lineno, line in enumerate(_read_text(txt).splitlines(), 1):
            tokens = line.split()
            if not tokens:
                continue
            what = f"line {lineno}"
            try:
                values = [float(t) for t in tokens]
            except ValueError:
                raise InputError(f"{what}: expected numbers, got '{line.strip()}'", txt) from None
            cls = values[0]
            if not (cls.is_integer() and cls >= 0):
                raise InputError(
                    f"{what}: the class index {tokens[0]} is not a non-negative integer", txt
                )
            # class + x/y pairs is an odd count; an even count carries a trailing confidence.
            coords, score = (values[1:-1], values[-1]) if len(values) % 2 == 0 else (values[1:], 1.0)
            if len(coords) < 6:
                raise InputError(
                    f"{what}: a polygon needs at least 3 points, got {len(coords) // 2} "
                    "(is this a box label rather than YOLO-seg?)",
                    txt,
                )
            points = np.asarray(coords).reshape(-1, 2)
            if not np.all((points >= -_YOLO_TOLERANCE) & (points <= 1 + _YOLO_TOLERANCE)):
                raise InputError(f"{what}: coordinates must be normalised to [0, 1]", txt)
            index = int(cls)
            if self._names is None:
                class_name = str(index)
            elif index in self._names:
                class_name = self._names[index]
            else:
                raise InputError(
                    f"{what}: class index {index} is not in {self._names_file} "
                    f"({len(self._names)} names)",
                    txt,
                )
            mask = _fill_polygons([np.clip(points, 0.0, 1.0) * (width, height)], shape)
            instances.append(self._instance(len(instances) + 1, class_name, score, mask, txt, what))
        return instances


class _IdPngSource(MaskSource):
    kind = "id-png"

    def read(self, frame_id: str, rgb_name: str, shape: tuple[int, int]) -> list[Instance]:
        png = self.path / f"{frame_id}.png"
        if not png.is_file():
            return []
        ids_image = read_image(png, color=False)
        _check_size(ids_image.shape, shape, png)
        ids = [int(v) for v in np.unique(ids_image) if v != 0]
        sidecar = png.with_suffix(".json")
        if not sidecar.is_file():
            return [
                self._instance(i, self._default_class, 1.0, ids_image == i, png, f"instance {i}")
                for i in ids
            ]
        classes = _read_sidecar(sidecar)
        unused = sorted(set(classes) - set(ids))
        if unused:
            raise InputError(
                f"instance {unused[0]}: the mask is empty (no pixels with this id in {png.name})",
                sidecar,
            )
        unlisted = [i for i in ids if i not in classes]
        if unlisted:
            raise InputError(
                f"instance {unlisted[0]} of {png.name} has no class in the sidecar", sidecar
            )
        return [
            self._instance(i, *classes[i], ids_image == i, sidecar, f"instance {i}") for i in ids
        ]


class _MaskFolderSource(MaskSource):
    kind = "mask-folder"

    def read(self, frame_id: str, rgb_name: str, shape: tuple[int, int]) -> list[Instance]:
        folder = self.path / frame_id
        if not folder.is_dir():
            return []
        pngs = [f for f in _list_dir(folder) if f.suffix.lower() == ".png"]
        named = sorted(((f, _MASK_NAME.fullmatch(f.name)) for f in pngs), key=_mask_order)
        instances = []
        for n, (file, match) in enumerate(named, 1):
            image = read_image(file, color=False)
            _check_size(image.shape, shape, file)
            if match:
                class_name = match["cls"]
                score = float(match["score"]) if match["score"] else 1.0
            else:
                class_name, score = self._default_class, 1.0
            instances.append(
                self._instance(n, class_name, score, image != 0, file, f"mask {file.name}")
            )
        return instances


def _mask_order(named: tuple[Path, re.Match | None]) -> tuple[int, int, str]:
    """Sort key of a mask file: indexed names first, in index order; others after them by name."""
    file, match = named
    return (0, int(match["index"]), file.name) if match else (1, 0, file.name)


def open_masks(
    path: str | Path, class_map: Mapping[str, str] | None = None, default_class: str = "strawberry"
) -> MaskSource:
    """Recognise the mask layout at ``path`` and open it.

    Parameters
    ----------
    path : str or Path
        A COCO ``.json`` file, or a folder of YOLO-seg ``.txt`` labels, of instance-id PNGs, or of
        per-frame folders of one PNG per mask (checked in that order).
    class_map : Mapping[str, str], optional
        Class name -> ``"ripe"``/``"unripe"``; overrides and extends :data:`DEFAULT_CLASS_MAP`.
        Names are compared lower-cased and stripped.
    default_class : str
        Class name of instances whose layout gives none (id PNGs without a sidecar, mask files
        not named ``<index>_<class>.png``).

    Returns
    -------
    MaskSource

    Raises
    ------
    InputError
        Naming ``path`` if it is missing, unreadable, malformed or of no known layout.
    """
    path = Path(path)
    labels = {**DEFAULT_CLASS_MAP, **_normalise_class_map(class_map or {})}
    if path.is_file():
        if path.suffix.lower() == ".json":
            return _CocoSource(path, labels, default_class)
        raise InputError(_NO_MASKS, path)
    if not path.is_dir():
        raise InputError("no such file or folder", path)
    entries = _list_dir(path)
    suffixes = {e.suffix.lower() for e in entries if e.is_file() and e.name.lower() != "classes.txt"}
    if ".txt" in suffixes:
        return _YoloSource(path, labels, default_class)
    if ".png" in suffixes:
        return _IdPngSource(path, labels, default_class)
    if any(e.is_dir() and any(f.suffix.lower() == ".png" for f in _list_dir(e)) for e in entries):
        return _MaskFolderSource(path, labels, default_class)
    raise InputError(_NO_MASKS, path)


def _basename(name: str) -> str:
    # COCO files written on Windows may use backslashes.
    return os.path.basename(name.replace("\\", "/"))


def _is_int(value: object) -> bool:
    # JSON true/false load as bool, a subclass of int.
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: object) -> bool:
    return _is_int(value) or isinstance(value, float)


def _list_dir(folder: Path) -> list[Path]:
    try:
        return list(folder.iterdir())
    except OSError as err:
        raise InputError(f"cannot read the folder: {err.strerror}", folder) from None


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except OSError as err:
        raise InputError(f"cannot read the file: {err.strerror}", path) from None
    except UnicodeDecodeError:
        raise InputError("the file is not UTF-8 text", path) from None


def _read_json(path: Path) -> object:
    try:
        return json.loads(_read_text(path))
    except json.JSONDecodeError as err:
        message = f"invalid JSON at line {err.lineno} column {err.colno}: {err.msg}"
        raise InputError(message, path) from None


def _check_size(mask_shape: tuple[int, int], shape: tuple[int, int], path: Path) -> None:
    if tuple(mask_shape) != tuple(shape):
        raise InputError(
            f"mask is {mask_shape[1]}x{mask_shape[0]} but the frame is {shape[1]}x{shape[0]}", path
        )


def _read_sidecar(path: Path) -> dict[int, tuple[str, object]]:
    """Instance id -> (class name, score) from an id PNG's JSON sidecar.

    Accepts ``{"1": "ripe"}`` and ``{"1": {"class": "ripe", "score": 0.9}}``; scores default to 1.
    """
    data = _read_json(path)
    if not isinstance(data, dict):
        raise InputError('expected a JSON object of instance id -> class, e.g. {"1": "ripe"}', path)
    classes: dict[int, tuple[str, object]] = {}
    for key, value in data.items():
        if not key.strip().isdigit() or int(key) == 0:
            raise InputError(f"key '{key}' is not a positive instance id", path)
        if isinstance(value, dict):
            if not isinstance(value.get("class"), str):
                raise InputError(f"instance {key} has no string 'class'", path)
            classes[int(key)] = (value["class"], value.get("score", 1.0))
        elif isinstance(value, str):
            classes[int(key)] = (value, 1.0)
        else:
            raise InputError(f"instance {key}: expected a class name or an object with 'class'", path)
    return classes


def _find_yolo_names(folder: Path) -> tuple[Path | None, dict[int, str] | None]:
    """The first class-name file in ``folder`` then its parent, and its index -> name table."""
    for directory in (folder, folder.parent):
        for name in _YOLO_NAME_FILES:
            file = directory / name
            if file.is_file():
                text = _read_text(file)
                parse = _classes_txt if name == "classes.txt" else _yaml_names
                return file, parse(text, file)
    return None, None


def _classes_txt(text: str, path: Path) -> dict[int, str]:
    names = [line.strip() for line in text.strip().splitlines()]
    if "" in names:
        raise InputError(f"line {names.index('') + 1} is empty: expected one class name per line", path)
    return dict(enumerate(names))


def _yaml_names(text: str, path: Path) -> dict[int, str]:
    """The ``names:`` entry of a YOLO dataset YAML, as a list or an index mapping, in flow
    (``[a, b]``, ``{0: a}``) or block (``- a``, ``0: a``) style; enough YAML for these files."""
    lines = [re.sub(r"(^|\s)#.*$", "", line).rstrip() for line in text.splitlines()]
    start = next((i for i, line in enumerate(lines) if re.match(r"names\s*:", line)), None)
    if start is None:
        raise InputError("no top-level 'names:' entry", path)
    inline = lines[start].split(":", 1)[1].strip()
    if inline.startswith("[") and inline.endswith("]"):
        items = [(None, v) for v in _split_flow(inline[1:-1])]
    elif inline.startswith("{") and inline.endswith("}"):
        items = [_key_value(kv) for kv in _split_flow(inline[1:-1])]
    elif not inline:
        block = []
        for line in lines[start + 1 :]:
            if line and not line[0].isspace():
                break
            if line.strip():
                block.append(line.strip())
        items = [(None, b[1:]) if b.startswith("-") else _key_value(b) for b in block]
    else:
        raise InputError(f"cannot parse names: '{inline}'", path)
    names: dict[int, str] = {}
    for position, (key, value) in enumerate(items):
        value = _unquote(value)
        if key is None:
            names[position] = value
        elif _unquote(key).isdigit():
            names[int(_unquote(key))] = value
        else:
            raise InputError(f"names: '{key.strip()}' is not a class index", path)
        if not value:
            raise InputError(f"names: class {key if key is not None else position} has no name", path)
    if not names:
        raise InputError("'names:' is empty", path)
    return names


def _key_value(entry: str) -> tuple[str, str]:
    key, _, value = entry.partition(":")
    return key, value


def _split_flow(text: str) -> list[str]:
    return [part for part in (p.strip() for p in text.split(",")) if part]


def _unquote(text: str) -> str:
    text = text.strip()
    if len(text) >= 2 and text[0] == text[-1] and text[0] in "'\"":
        return text[1:-1]
    return text


def _fill_polygons(polygons: list[np.ndarray], shape: tuple[int, int]) -> np.ndarray:
    """Rasterise the union of polygons: a pixel is in when its centre is inside (even-odd rule).

    This is the rule pycocotools approximates; cv2.fillPoly also fills every pixel the outline
    touches, which grows a 12-pixel-radius disc by about a tenth in area.

    Parameters
    ----------
    polygons : list of ndarray
        Each (k, 2) float pixel coordinates (x, y), k >= 3, pixel (0, 0) covering [0, 1]^2.
    shape : tuple of int
        Output (height, width).

    Returns
    -------
    ndarray
        (height, width) bool mask.
    """
    height, width = shape
    centres = np.arange(height) + 0.5
    mask = np.zeros(shape, dtype=bool)
    for polygon in polygons:
        start, end = polygon, np.roll(polygon, -1, axis=0)
        # Edges crossing each row's centre line, half-open in y so a shared vertex counts once.
        below = centres[:, None] >= start[:, 1], centres[:, None] >= end[:, 1]
        rows, edges = np.nonzero(below[0] != below[1])
        t = (centres[rows] - start[edges, 1]) / (end[edges, 1] - start[edges, 1])
        x = start[edges, 0] + t * (end[edges, 0] - start[edges, 0])
        # Each crossing toggles inside/outside from the first pixel whose centre lies right of it.
        toggles = np.zeros((height, width + 1), dtype=np.int32)
        np.add.at(toggles, (rows, np.clip(np.ceil(x - 0.5), 0, width).astype(np.intp)), 1)
        mask |= np.cumsum(toggles[:, :width], axis=1) % 2 == 1
    return mask


def _coco_mask(segmentation: object, shape: tuple[int, int]) -> np.ndarray:
    """Decode a COCO segmentation (polygons, uncompressed or compressed RLE) into a (h, w) bool
    mask; raises ValueError describing what is malformed."""
    if isinstance(segmentation, list):
        if not segmentation:
            raise ValueError("the segmentation is an empty polygon list")
        polygons = []
        for polygon in segmentation:
            if not isinstance(polygon, list) or not all(_is_number(v) for v in polygon):
                raise ValueError("a polygon must be a flat list of numbers [x1, y1, x2, y2, ...]")
            if len(polygon) < 6 or len(polygon) % 2:
                raise ValueError(f"a polygon needs at least 3 x, y pairs, got {len(polygon)} numbers")
            polygons.append(np.asarray(polygon, dtype=np.float64).reshape(-1, 2))
        return _fill_polygons(polygons, shape)
    if not isinstance(segmentation, dict) or not {"counts", "size"} <= segmentation.keys():
        raise ValueError(
            "the segmentation must be a list of polygons or an RLE object with 'counts' and 'size'"
        )
    if segmentation["size"] != list(shape):
        raise ValueError(
            f"the RLE size {segmentation['size']!r} is not the image's [height, width] {list(shape)}"
        )
    counts = segmentation["counts"]
    if isinstance(counts, str):
        counts = _rle_string_counts(counts)
    elif not isinstance(counts, list) or not all(_is_int(c) for c in counts):
        raise ValueError("RLE counts must be a list of integers or a compressed string")
    return _rle_decode(counts, shape)


def _rle_string_counts(text: str) -> list[int]:
    """Run lengths from a COCO compressed RLE string (cocoapi ``rleFrString``).

    Each run is a signed integer in little-endian groups of 5 bits, one character per group
    (``chr(48 + bits)``, bit 0x20 = more groups follow, bit 0x10 of the last group = sign); from
    the fourth run on, the value is stored as the difference to the run two before.
    """
    counts: list[int] = []
    value, shift = 0, 0
    for char in text:
        group = ord(char) - 48
        if not 0 <= group < 64:
            raise ValueError(f"invalid character {char!r} in compressed RLE counts")
        value |= (group & 0x1F) << shift
        shift += 5
        if group & 0x20:
            continue
        if group & 0x10:
            value |= -1 << shift
        if len(counts) > 2:
            value += counts[-2]
        if value < 0:
            raise ValueError("compressed RLE counts decode to a negative run length")
        counts.append(value)
        value, shift = 0, 0
    if shift:
        raise ValueError("compressed RLE counts are truncated")
    return counts


def _rle_decode(counts: list[int], shape: tuple[int, int]) -> np.ndarray:
    """Expand COCO run lengths (alternating 0 and 1 runs, starting with 0, column-major) into a
    (h, w) bool mask; raises ValueError unless the runs are non-negative and cover h * w pixels."""
    runs = np.asarray(counts, dtype=np.int64)
    if (runs < 0).any():
        raise ValueError("RLE counts must not be negative")
    if runs.sum() != shape[0] * shape[1]:
        raise ValueError(
            f"RLE counts cover {int(runs.sum())} pixels, "
            f"not {shape[0]}x{shape[1]} = {shape[0] * shape[1]}"
        )
    flat = np.repeat(np.arange(len(runs)) % 2 == 1, runs)
    return flat.reshape(shape, order="F")


def write_id_masks(folder: str | Path, frame_id: str, ids: np.ndarray, classes: Mapping[int, str]) -> None:
    """Write one frame in the ``id-png`` layout: ``<frame_id>.png`` (uint16 instance ids, 0 =
    background) and the ``<frame_id>.json`` sidecar naming each id's class; ids absent from
    ``classes`` are written as background."""
    folder = Path(folder)
    keep = np.isin(ids, list(classes))
    write_png(folder / f"{frame_id}.png", np.where(keep, ids, 0).astype(np.uint16))
    write_json(folder / f"{frame_id}.json", {str(k): v for k, v in sorted(classes.items())})
