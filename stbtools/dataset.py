"""Dataset folders: ``stbtools dataset validate|split|stats|export``.

A dataset folder is any stbtools output folder (``synth scenes``, ``annotate align``, ...): its
``batch-log.jsonl`` lists every file each sample wrote with its size and sha256, which is the
manifest ``validate`` checks. The completion pairs in it (published ``.npz`` format) are what
``split``, ``stats`` and ``export`` work on. Splits are by berry: the translated copies of one
berry share the rotation of ``transform_gt`` (see :func:`stbtools.complete.train.load_pairs`), so
they always land in the same split.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from stbtools.batch import LOG, MANIFEST, hash_bytes
from stbtools.complete.train import load_pairs, split_by_group
from stbtools.errors import ConfigError, InputError, StbError
from stbtools.io.atomic import write_bytes, write_json
from stbtools.io.paths import check_name, referenced
from stbtools.io.clouds import CompletionPair, read_cloud, read_pair, write_pair
from stbtools.synth.dataset import STAT_NAMES, pair_statistics

SPLITS = ("train", "val", "test")
SPLIT_FILE = "split.json"
PCN_CATEGORY = "strawberry"


# --- validate ------------------------------------------------------------------------------------


def _parse_check(path: Path) -> str | None:
    """Why ``path`` cannot be read as what its suffix says, or None."""
    suffix = path.suffix.lower()
    try:
        if suffix == ".json":
            json.loads(path.read_text())
        elif suffix == ".npz" and path.name != "occupancy.npz":
            read_pair(path)
        elif suffix in (".ply", ".pcd", ".xyz"):
            read_cloud(path)
        elif suffix == ".png":
            import cv2

            if cv2.imread(str(path), cv2.IMREAD_UNCHANGED) is None:
                return "not a readable PNG"
    except StbError as exc:
        return exc.message
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        return f"unreadable: {exc}"
    return None


def validate(folder: str | Path) -> dict:
    """Check every file the manifest (``batch-log.jsonl``) lists: present, of the recorded size
    and sha256, and readable as its format. Returns ``{"files": n, "problems": [{path, problem}]}``;
    raises :class:`InputError` when the folder has no manifest at all."""
    folder = Path(folder)
    if not (folder / MANIFEST).is_file() or not (folder / LOG).is_file():
        raise InputError(f"no {MANIFEST} and {LOG}: not an stbtools dataset folder", folder)
    problems, files = [], 0
    for number, line in enumerate((folder / LOG).read_text().splitlines(), 1):
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            problems.append({"path": LOG, "problem": f"line {number} is not JSON (a killed run?)"})
            continue
        if record.get("status") != "done":
            continue
        for out in record["outputs"]:
            files += 1
            path = folder / out
            if not path.is_file():
                problems.append({"path": out, "problem": "missing"})
                continue
            size, digest = record.get("sizes", {}).get(out), record.get("sha256", {}).get(out)
            if size is not None and path.stat().st_size != size:
                problems.append({"path": out, "problem": f"size {path.stat().st_size} bytes, manifest says {size}"})
            elif digest is not None and hash_bytes(path) != digest:
                problems.append({"path": out, "problem": "sha256 differs from the manifest (changed since written)"})
            elif (why := _parse_check(path)) is not None:
                problems.append({"path": out, "problem": f"corrupt: {why}"})
    return {"folder": str(folder), "files": files, "problems": problems}


# --- pairs, split, stats ---------------------------------------------------------------------------


def pair_folders(folder: str | Path) -> list[Path]:
    """Every folder under ``folder`` (itself included) that holds ``.npz`` completion pairs."""
    folder = Path(folder)
    found = sorted({p.parent for p in folder.rglob("*.npz") if p.name != "occupancy.npz"})
    if not found:
        raise InputError("no .npz completion pairs in the folder or below it", folder)
    return found


def split_pairs(folder: str | Path, val_fraction: float = 0.1, test_fraction: float = 0.1, seed: int = 0) -> dict:
    """A seeded split of the pairs under ``folder`` by berry (groups of ``load_pairs``): about
    ``test_fraction`` of the berries to test, ``val_fraction`` to val, the rest to train. Returns
    ``{"seed", "fractions", "train": [...], "val": [...], "test": [...]}``, paths relative to ``folder``."""
    if not (0 < val_fraction and 0 < test_fraction and val_fraction + test_fraction < 1):
        raise ConfigError("--val-fraction and --test-fraction must be > 0 and add up to less than 1")
    folder = Path(folder)
    pairs = load_pairs(pair_folders(folder))
    files = _pair_files(folder)
    rest, test = split_by_group(pairs.groups, test_fraction, seed)
    train, val = split_by_group([pairs.groups[i] for i in rest], val_fraction / (1 - test_fraction), seed + 1)
    names = {"train": rest[train], "val": rest[val], "test": test}
    return {"seed": seed, "fractions": {"val": val_fraction, "test": test_fraction},
            "berries": len(set(pairs.groups)),
            **{s: sorted(files[i] for i in names[s]) for s in SPLITS}}  # fmt: skip


def _pair_files(folder: Path) -> list[str]:
    """Pair paths relative to ``folder``, in the order of ``load_pairs(pair_folders(folder))``."""
    return [str((f / p).relative_to(folder)) for f in pair_folders(folder)
            for p in sorted(x.name for x in f.glob("*.npz"))]  # fmt: skip


def stats(folder: str | Path) -> dict:
    """Counts (pairs, distinct berries, folders) and per-pair statistics of the partials
    (:data:`stbtools.synth.dataset.STAT_NAMES`: p10, median, p90)."""
    folder = Path(folder)
    folders = pair_folders(folder)
    pairs = load_pairs(folders)
    table = pair_statistics([folder / f for f in _pair_files(folder)])
    return {
        "pairs": len(pairs.stems), "berries": len(set(pairs.groups)),
        "folders": {str(f.relative_to(folder)) or ".": len(list(f.glob("*.npz"))) for f in folders},
        "partial_points": {"min": min(map(len, pairs.partials)), "max": max(map(len, pairs.partials))},
        "statistics": {k: {"p10": float(np.percentile(v, 10)), "median": float(np.median(v)),
                           "p90": float(np.percentile(v, 90)), "meaning": STAT_NAMES[k]} for k, v in table.items()},
    }  # fmt: skip


# --- export --------------------------------------------------------------------------------------


def write_pcd(path: Path, points: np.ndarray) -> None:
    """A binary PCD v0.7 file of (n, 3) points, float32 x y z (what PCN-style loaders read)."""
    points = np.ascontiguousarray(points, dtype="<f4")
    header = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n"
              f"COUNT 1 1 1\nWIDTH {len(points)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(points)}\nDATA binary\n")  # fmt: skip
    write_bytes(path, header.encode("ascii") + points.tobytes())


def export(folder: str | Path, out: str | Path, layout: str = "npz", split: dict | None = None) -> dict:
    """Export the pairs under ``folder`` by split (``split`` as :func:`split_pairs` returns; by
    default a seed-0 split) to ``out``:

    - ``npz``: ``out/<split>/<name>.npz``, the published pair format (``src_pcd``,
      ``model_pcd_transformed``, ``transform_gt``), for PointAttN-style training code;
    - ``pcn``: ``out/<split>/partial/strawberry/<name>/00.pcd`` and
      ``out/<split>/complete/strawberry/<name>.pcd`` with ``out/PCN.json`` (the PCN / PoinTr layout).

    Names join the pair's folder and stem with ``__`` so that equal stems in two folders stay apart.
    Returns the number of pairs per split.
    """
    folder, out = Path(folder), Path(out)
    if layout not in ("npz", "pcn"):
        raise ConfigError(f"unknown export layout '{layout}' (known: npz, pcn)")
    if out.exists() and any(out.iterdir()):
        raise InputError("export folder is not empty; choose an empty folder", out)
    split = split or split_pairs(folder)
    ids: dict[str, list[str]] = {}
    for name in SPLITS:
        ids[name] = []
        for rel in split.get(name, []):
            path = referenced(folder, rel, f"split entry of {name}", base=folder)
            pair = read_pair(path)
            if pair.complete is None:
                raise InputError("pair has no ground truth ('model_pcd_transformed') to export", path)
            model = check_name(rel.removesuffix(".npz").replace("/", "__"), path)
            ids[name].append(model)
            if layout == "npz":
                write_pair(out / name / f"{model}.npz", CompletionPair(pair.partial, pair.complete, pair.transform))
            else:
                write_pcd(out / name / "partial" / PCN_CATEGORY / model / "00.pcd", pair.partial)
                write_pcd(out / name / "complete" / PCN_CATEGORY / f"{model}.pcd", pair.complete)
    if layout == "pcn":
        write_json(out / "PCN.json", [{"taxonomy_id": PCN_CATEGORY, "taxonomy_name": PCN_CATEGORY, **ids}])
    write_json(out / SPLIT_FILE, split)
    return {name: len(v) for name, v in ids.items()}
