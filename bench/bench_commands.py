"""Whole-command benchmark: every main command timed end to end as a user runs it (a new process,
start-up included), beside what it is compared with, in the same run.

Run by hand, never in CI:

    .venv/bin/python bench/bench_commands.py                      # every command, this checkout
    .venv/bin/python bench/bench_commands.py --before ../old-tree # and another checkout, interleaved
    .venv/bin/python bench/bench_commands.py --only segment-poly,complete-learned --repeats 5

Each command runs as ``python -m stbtools ...`` with the checkout as its working folder (so that
the checkout's own package is imported), into a fresh output folder, on N and on 2N samples; the
per-sample cost is the slope ``(t(2N) - t(N)) / N`` and the fixed cost (start-up: the interpreter,
imports, weights, the output folder) ``t(N) - N * slope``, both from the processes' CPU time
(user + system; wall time beside it) and the least of ``--repeats`` rounds (``--median``: their
medians), the sizes, commands and checkouts interleaved round by round, so that a busy machine
slows them alike. The in-process compute is timed once a round the same way (``process_time``).

Beside each command, in the same run:

- **compute**: the stage's algorithm alone, in this process, on the same samples, inputs already in
  memory (segment: ``denoise_frame`` + masks to instances with ``extract_instances``, with
  ``segment_by_colour`` on the colour and the raw depth for the colour segmenter; denoise:
  ``denoise_frame`` + the back-projected scene cloud; complete: ``complete_with_sigma(completer,
  [partial])`` per berry, and for the learned method the network's forward pass alone; annotate
  align: ``align_template``). The command's per-sample overhead is its slope minus this: reading,
  decoding, writing, hashing and logging.
- **Open3D chain** (segment): the usual Open3D pipeline as a whole command too, this same script
  run with ``--o3d-chain`` (imports numpy, OpenCV and Open3D only): per frame read the PNGs with
  OpenCV, 5x5 median blur, ``create_from_rgbd_image``, the voxel density filter by
  ``voxel_down_sample_and_trace`` (0.05 m, at least 30 points), ``remove_statistical_outlier(20, 2.0)``
  on the scene, the COCO polygons filled with ``cv2.fillPoly``, per berry the points under its
  mask and the MAD filter, one PLY per berry with ``o3d.io.write_point_cloud`` and a JSON index;
  the same steps as ``bench_denoise_segment.py``, whole-process.
- **before** (``--before TREE``): the same commands from another checkout, into the same output
  path, whose outputs are also compared byte for byte with this one's (``manifest.json`` and
  ``batch-log.jsonl`` left out: they hold times, versions and the command line; JSON files that
  differ only in the planner's timing fields are reported as such). ``--after-pythonpath DIR``
  gives the timed checkout's commands alone a PYTHONPATH (e.g. an optional package installed with
  ``pip install --target DIR``), to measure what it buys against ``--before`` the same checkout.

Start-up alone is timed too: ``python -c pass``, ``import torch``, ``stbtools --help`` and each
command's ``--help`` (which imports the command's module).

Everything runs on one pinned core (children inherit the affinity; ``--no-pin`` turns it off)
except ``demo``, which the targets give on 2 idle cores: it runs with every core this process
was given. Targets (the issue's):

- ``segment`` with COCO polygon masks: at least 20x faster per frame than the Open3D chain,
  and its per-frame overhead beyond the compute no more than the compute itself;
- ``complete`` (default method) on the 67 published test pairs: per-berry cost beyond the network
  at most 5 ms, and the whole command within 5 s (its CPU time: what it takes on the pinned core
  when no other job wants that core; the wall time is printed beside it);
- ``demo`` with its defaults within 30 s (wall; its CPU time beside it, since a busy machine
  stretches the wall time).

The exit status is 1 if a command fails, outputs of the two checkouts differ, or a target is missed.
"""

from __future__ import annotations

import argparse
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from common import Timing, single_core

ALL_CPUS = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []

CASES = (
    "startup",
    "segment-poly",
    "segment-rle",
    "segment-rle-string",
    "segment-colour",
    "o3d-chain",
    "denoise",
    "complete-learned",
    "complete-template",
    "complete-ellipsoid",
    "complete-mirror",
    "complete-none",
    "annotate-align",
    "synth-scenes",
    "synth-clusters",
    "evaluate",
    "demo",
)


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=12, help="N frames (1280x720) of segment and denoise (default 12)")
    p.add_argument("--baseline-frames", type=int, default=2, help="N frames of the Open3D chain (default 2)")
    p.add_argument("--align-pairs", type=int, default=8, help="N pairs of annotate align (default 8)")
    p.add_argument("--scenes", type=int, default=4, help="N scenes of synth scenes (default 4)")
    p.add_argument(
        "--clusters", type=int, default=2, help="N cluster scenes of synth clusters and evaluate (default 2)"
    )
    p.add_argument("--repeats", type=int, default=5, help="rounds (default 5)")
    p.add_argument(
        "--median", action="store_true", help="make the slopes of the rounds' medians (default: their least)"
    )
    p.add_argument("--demo-repeats", type=int, default=1, help="runs of demo (default 1; about 30 s each)")
    p.add_argument("--only", default="", help=f"comma-separated cases (default all): {', '.join(CASES)}")
    p.add_argument("--skip", default="", help="comma-separated cases to leave out")
    p.add_argument(
        "--data",
        default=os.path.join(HERE, "..", "..", "shared", "seed-data", "test"),
        help="the published test pairs (default ../shared/seed-data/test)",
    )
    p.add_argument("--tree", default=os.path.dirname(HERE), help="checkout to time (default: this one)")
    p.add_argument("--before", default="", help="another checkout to time beside it (e.g. a `git archive` of main)")
    p.add_argument(
        "--after-pythonpath",
        default="",
        help="PYTHONPATH of the timed checkout's commands only, e.g. a folder with isal installed "
        "(pip install --target DIR isal) against --before of the same checkout without it",
    )
    p.add_argument("--work", default="", help="folder for data and outputs (default: a new temporary one, removed)")
    p.add_argument("--keep", action="store_true", help="keep the work folder")
    p.add_argument("--json", default="", help="also write the measured numbers to this JSON file")
    p.add_argument("--no-pin", action="store_true", help="do not pin to one CPU")
    p.add_argument("--o3d-chain", nargs=3, metavar=("FRAMES", "COCO", "OUT"), help=argparse.SUPPRESS)
    return p.parse_args()


ARGS = parse_args() if __name__ == "__main__" else None
MEDIAN = bool(ARGS and ARGS.median)
if ARGS is not None:
    single_core(pin=not ARGS.no_pin)  # before numpy, OpenCV, Open3D and torch are imported

import json
import resource
import shutil
import subprocess
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

cv2.setNumThreads(1)

SHAPE = (720, 1280)
TARGET_SEGMENT_RATIO = 20.0
TARGET_COMPLETE_BEYOND_MS = 5.0
TARGET_COMPLETE_S = 5.0
TARGET_DEMO_S = 30.0
# Outputs that hold times, versions or the command line: left out of the byte comparison.
VOLATILE = {"manifest.json", "batch-log.jsonl"}
# Fields of JSON outputs that are measured times (the planner's): a JSON file differing only in
# these counts as the same result.
TIMING_KEYS = {"plan_s", "plan_ms_median", "plan_total_s", "timing", "timings_s", "collision_check_s"}


# --------------------------------------------------------------------------- the Open3D chain


def o3d_chain(frames: Path, coco_file: Path, out: Path) -> None:
    """The usual Open3D pipeline as one command (``--o3d-chain FRAMES COCO OUT``); imports only
    numpy, OpenCV and Open3D (and the standard library), as a script written that way would."""
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    cam = json.loads((frames / "camera.json").read_text())
    intrinsic = o3d.camera.PinholeCameraIntrinsic(
        cam["width"], cam["height"], cam["fx"], cam["fy"], cam["cx"], cam["cy"]
    )
    coco = json.loads(coco_file.read_text())
    by_image: dict[int, list[dict]] = {}
    for ann in coco["annotations"]:
        by_image.setdefault(ann["image_id"], []).append(ann)
    names = {c["id"]: c["name"] for c in coco["categories"]}
    for image in coco["images"]:
        frame = Path(image["file_name"]).stem
        bgr = cv2.imread(str(frames / "rgb" / image["file_name"]), cv2.IMREAD_COLOR)
        depth = cv2.imread(str(frames / "depth" / f"{frame}.png"), cv2.IMREAD_UNCHANGED)
        depth = cv2.medianBlur(depth, 5)
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(bgr[:, :, ::-1])),
            o3d.geometry.Image(depth),
            depth_scale=cam["depth_scale"],
            depth_trunc=2.0,
            convert_rgb_to_intensity=False,
        )
        pcd = o3d.geometry.PointCloud.create_from_rgbd_image(rgbd, intrinsic)
        pixel = np.flatnonzero(np.asarray(rgbd.depth).ravel() > 0)  # row-major, as bench_denoise_segment checks
        _, _, members = pcd.voxel_down_sample_and_trace(0.05, pcd.get_min_bound(), pcd.get_max_bound(), False)
        dense = [np.asarray(m) for m in members if len(m) >= 30]
        kept = np.sort(np.concatenate(dense)) if dense else np.zeros(0, np.int64)
        filtered = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(pcd.points)[kept]))
        filtered.colors = o3d.utility.Vector3dVector(np.asarray(pcd.colors)[kept])
        pixel = pixel[kept]
        filtered, inliers = filtered.remove_statistical_outlier(nb_neighbors=20, std_ratio=2.0)
        pixel = pixel[np.asarray(inliers, dtype=np.int64)]
        points, colours = np.asarray(filtered.points), np.asarray(filtered.colors)
        (out / frame).mkdir(parents=True, exist_ok=True)
        index = []
        for k, ann in enumerate(by_image.get(image["id"], []), start=1):
            mask = np.zeros(depth.shape, np.uint8)
            polygons = [np.round((np.reshape(p, (-1, 2)) - 0.5) * 256).astype(np.int32) for p in ann["segmentation"]]
            cv2.fillPoly(mask, polygons, 1, lineType=cv2.LINE_8, shift=8)
            select = mask.ravel()[pixel].astype(bool)
            berry, berry_colours = points[select], colours[select]
            if len(berry) >= 3:
                dist = np.linalg.norm(berry - berry.mean(axis=0), axis=1)
                median = np.median(dist)
                keep = dist <= median + 3.0 * np.median(np.abs(dist - median))
                berry, berry_colours = berry[keep], berry_colours[keep]
            if len(berry) < 30:
                continue
            cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(berry))
            cloud.colors = o3d.utility.Vector3dVector(berry_colours)
            name = f"{k:03d}_{names[ann['category_id']]}.ply"
            o3d.io.write_point_cloud(str(out / frame / name), cloud, write_ascii=False)
            index.append({"id": k, "cloud": name, "points": len(berry)})
        (out / frame / "instances.json").write_text(json.dumps(index, indent=2))


# --------------------------------------------------------------------------- running commands


@dataclass(frozen=True)
class Tree:
    name: str
    path: Path
    pythonpath: str = ""  # PYTHONPATH of its commands (e.g. a folder holding an optional package)


def pick(timing: Timing, cpu: bool) -> float:
    """The statistic the slopes are made of: the least of the rounds (``--median``: their median)."""
    if MEDIAN:
        return timing.cpu_median if cpu else timing.median
    return timing.cpu_best if cpu else timing.best


def child_env(pythonpath: str = "") -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1", COLUMNS="120")
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    return env


def run_timed(argv: Sequence[str], cwd: Path, all_cores: bool = False, pythonpath: str = "") -> tuple[float, float]:
    """(wall seconds, CPU seconds) of one process; exits the benchmark when it fails."""

    def widen() -> None:  # the demo's target is for two idle cores
        if ALL_CPUS:
            os.sched_setaffinity(0, set(ALL_CPUS))

    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    done = subprocess.run(
        list(argv),
        cwd=cwd,
        env=child_env(pythonpath),
        capture_output=True,
        preexec_fn=widen if all_cores else None,
    )
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode != 0:
        sys.stdout.write(done.stdout.decode(errors="replace")[-3000:])
        sys.stdout.write(done.stderr.decode(errors="replace")[-3000:])
        sys.exit(f"failed ({done.returncode}): {' '.join(map(str, argv))} in {cwd}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def stbtools(tree: Tree, *args: object) -> list[str]:
    return [sys.executable, "-m", "stbtools", *map(str, args)]


# --------------------------------------------------------------------------- data


def polygons_of(mask: np.ndarray) -> list[list[float]]:
    """COCO polygons (outer contours through the rim pixels' centres, simplified to within half a
    pixel, as a detector's polygons are) of a bool mask."""
    contours, _ = cv2.findContours(mask.view(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    polygons = []
    for contour in contours:
        simple = cv2.approxPolyDP(contour, 0.5, True).reshape(-1, 2).astype(np.float64) + 0.5
        if len(simple) >= 3:
            polygons.append([round(float(v), 2) for v in simple.ravel()])
    return polygons


def make_cocos(frames: Path, coco_rle: dict, ids: list[str], out: Path) -> dict[str, Path]:
    """COCO files of the frames ``ids``: polygons (from the instance-id masks), uncompressed RLE
    (synth scenes' own) and compressed RLE strings. Returns kind -> path."""
    from bench_masks import rle

    names = {f"{i}.png" for i in ids}
    images = [im for im in coco_rle["images"] if im["file_name"] in names]
    keep = {im["id"] for im in images}
    annotations = [a for a in coco_rle["annotations"] if a["image_id"] in keep]
    base = {"images": images, "categories": coco_rle["categories"]}
    image_of = {im["id"]: im["file_name"] for im in images}
    poly, string = [], []
    ids_images: dict[str, np.ndarray] = {}
    for ann in annotations:
        name = image_of[ann["image_id"]]
        if name not in ids_images:
            ids_images[name] = cv2.imread(str(frames / "masks" / name), cv2.IMREAD_UNCHANGED)
        counts = ann["segmentation"]["counts"]
        flat = np.repeat(np.arange(len(counts)) % 2 == 1, counts)
        mask = flat.reshape(SHAPE[::-1]).T  # COCO RLE is column-major
        poly.append({**ann, "segmentation": polygons_of(np.ascontiguousarray(mask))})
        string.append({**ann, "segmentation": {"size": list(SHAPE), "counts": rle(mask)[1]}})
    paths = {}
    for kind, anns in (("poly", poly), ("rle", annotations), ("rle-string", string)):
        paths[kind] = out / f"coco-{kind}.json"
        paths[kind].write_text(json.dumps({**base, "annotations": anns}))
    return paths


def subset_frames(src: Path, ids: list[str], out: Path) -> Path:
    """A frames folder holding the frames ``ids`` of ``src`` (hard links where possible)."""
    for sub in ("rgb", "depth"):
        (out / sub).mkdir(parents=True)
    shutil.copy(src / "camera.json", out / "camera.json")
    for i in ids:
        for sub in ("rgb", "depth"):
            link_or_copy(src / sub / f"{i}.png", out / sub / f"{i}.png")
    return out


def fresh(path: Path) -> Path:
    """``path``, removed if it exists (its parent made)."""
    if path.exists():
        shutil.rmtree(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy(src, dst)


# --------------------------------------------------------------------------- compute, in process


Work = Callable[[], int]  # does the work once, returns the number of samples


def segment_work(frames: Path, ids: list[str], masks: Path | str) -> dict[str, Work]:
    from stbtools.colour_segment import segment_by_colour
    from stbtools.denoise import denoise_frame
    from stbtools.io.frames import read_camera, read_frame
    from stbtools.io.masks import open_masks
    from stbtools.segment import SegmentConfig, extract_instances

    config = SegmentConfig()
    camera = read_camera(frames / "camera.json")
    loaded = [read_frame(frames, i, camera) for i in ids]
    source = None if masks == "colour" else open_masks(masks)
    detections = [None if source is None else source.read(f.id, f"{f.id}.png", f.depth.shape) for f in loaded]

    def work() -> int:
        for frame, dets in zip(loaded, detections):
            # The colour segmenter sees the frame's raw depth, as segment_folder gives it.
            found = (
                segment_by_colour(frame.rgb, config.colour, depth_m=frame.depth_m(), camera=camera)
                if dets is None
                else dets
            )
            extract_instances(denoise_frame(frame, config.denoise), found, config)
        return len(loaded)

    return {"compute": work}


def denoise_work(frames: Path, ids: list[str]) -> dict[str, Work]:
    from stbtools.denoise import denoise_frame
    from stbtools.io.frames import read_camera, read_frame

    camera = read_camera(frames / "camera.json")
    loaded = [read_frame(frames, i, camera) for i in ids]

    def work() -> int:
        for frame in loaded:
            denoise_frame(frame).cloud()
        return len(loaded)

    return {"compute": work}


def complete_work(method: str, files: list[Path]) -> dict[str, Work]:
    from stbtools.complete import CompleteConfig, complete_with_sigma, make_completer
    from stbtools.io.clouds import read_partial

    completer = make_completer(CompleteConfig(method))  # type: ignore[arg-type]
    partials = [read_partial(f).partial for f in files]

    def work() -> int:
        for p in partials:
            complete_with_sigma(completer, [p])  # with the default uncertainty, as the command
        return len(partials)

    works = {"compute": work}
    if method == "learned":
        import torch

        from stbtools.complete.learned import UNIT_M, resample

        torch.set_num_threads(1)
        learned = getattr(completer, "learned", completer)  # the network inside the uncertainty's wrapper
        n = learned.config.input_points
        inputs = [torch.tensor(((resample(p, n) - p.mean(0)) / UNIT_M)[None], dtype=torch.float32) for p in partials]

        def forward() -> int:
            with torch.no_grad():
                for x in inputs:
                    learned.network(x)
            return len(inputs)

        works["network"] = forward
    return works


def align_work(files: list[Path]) -> dict[str, Work]:
    from stbtools.align import AlignConfig, align_template, load_template
    from stbtools.data import template_path
    from stbtools.io.clouds import read_partial

    template = load_template(template_path("default"))
    partials = [read_partial(f).partial for f in files]

    def work() -> int:
        for p in partials:
            align_template(p, template, AlignConfig(), 0)
        return len(partials)

    return {"compute": work}


# --------------------------------------------------------------------------- comparing outputs


def without_timings(value: object) -> object:
    """A JSON value with its timing fields (:data:`TIMING_KEYS`) left out, at any depth."""
    if isinstance(value, dict):
        return {k: without_timings(v) for k, v in value.items() if k not in TIMING_KEYS}
    if isinstance(value, list):
        return [without_timings(v) for v in value]
    return value


def compare_outputs(a: Path, b: Path) -> tuple[list[str], list[str]]:
    """(relative paths whose bytes differ, or that only one side has; JSON files among those that
    are equal once their timing fields are left out). Volatile files are left out."""

    def files(root: Path) -> dict[str, Path]:
        return {str(p.relative_to(root)): p for p in root.rglob("*") if p.is_file() and p.name not in VOLATILE}

    fa, fb = files(a), files(b)
    problems = [f"only in {'after' if n in fa else 'before'}: {n}" for n in sorted(set(fa) ^ set(fb))]
    timed = []
    for n in sorted(set(fa) & set(fb)):
        if fa[n].read_bytes() == fb[n].read_bytes():
            continue
        if n.endswith(".json"):
            pair = [without_timings(json.loads(f.read_text())) for f in (fa[n], fb[n])]
            if pair[0] == pair[1]:
                timed.append(n)
                continue
        problems.append(f"differs: {n}")
    return problems, timed


# --------------------------------------------------------------------------- the cases


@dataclass
class Case:
    name: str
    what: str  # the sample's name, for the table
    sizes: tuple[int, int]
    argv: Callable[[Tree, int, Path], list[str]]
    trees: list[Tree]
    works: dict[str, Work] = field(default_factory=dict)  # in-process baselines
    timings: dict[tuple[str, int], Timing] = field(default_factory=dict)
    compute: dict[str, Timing] = field(default_factory=dict)  # per sample, seconds
    outputs: dict[str, Path] = field(default_factory=dict)  # tree name -> the last round's output (larger size)

    def slope(self, tree: str, cpu: bool) -> float:
        """Seconds per sample: (t(2N) - t(N)) / N, of the CPU time or the wall time."""
        n1, n2 = self.sizes
        return (pick(self.timings[tree, n2], cpu) - pick(self.timings[tree, n1], cpu)) / (n2 - n1)

    def fixed(self, tree: str, cpu: bool) -> float:
        return pick(self.timings[tree, self.sizes[0]], cpu) - self.sizes[0] * self.slope(tree, cpu)

    def compute_s(self, name: str = "compute", cpu: bool = True) -> float | None:
        t = self.compute.get(name)
        return None if t is None else pick(t, cpu)


def time_work(work: Work) -> tuple[float, float]:
    """(wall, CPU) seconds per sample of one run of ``work``."""
    w0, c0 = time.perf_counter(), time.process_time()
    count = work()
    return (time.perf_counter() - w0) / count, (time.process_time() - c0) / count


def main(args: argparse.Namespace) -> int:
    selected = [c for c in (args.only.split(",") if args.only else CASES) if c]
    selected = [c for c in selected if c not in args.skip.split(",")]
    unknown = sorted(set(selected) - set(CASES))
    if unknown:
        sys.exit(f"unknown cases {unknown}; known: {', '.join(CASES)}")
    trees = [Tree("after", Path(args.tree).resolve(), args.after_pythonpath)]
    if args.before:
        trees.append(Tree("before", Path(args.before).resolve()))
    after = trees[0]
    sys.path.insert(0, str(after.path))  # the in-process compute runs the checkout being timed
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="bench-commands-"))
    work.mkdir(parents=True, exist_ok=True)
    data = work / "data"
    if data.exists():
        shutil.rmtree(data)
    data.mkdir()
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    print(
        f"whole-command benchmark: {', '.join(f'{t.name} = {t.path}' + (f' (PYTHONPATH {t.pythonpath})' if t.pythonpath else '') for t in trees)}; "
        f"CPUs {cpus} of {ALL_CPUS} ({'pinned' if not args.no_pin else 'NOT pinned'}), {args.repeats} rounds; "
        f"work folder {work}",
        flush=True,
    )

    # ---- data (not timed)
    n, nb = args.frames, args.baseline_frames
    frames: dict[int, Path] = {}
    cocos: dict[int, dict[str, Path]] = {}
    frame_ids: dict[int, list[str]] = {}
    if any(c.startswith(("segment", "denoise", "o3d")) for c in selected):
        count = max(2 * n, 2 * nb)
        run_timed(
            stbtools(after, "synth", "scenes", data / "scenes", "--count", count, "--camera", "1280x720"), after.path
        )
        source = data / "scenes" / "frames"
        coco_rle = json.loads((data / "scenes" / "coco.json").read_text())
        all_ids = sorted(p.stem for p in (source / "rgb").glob("*.png"))
        for k in sorted({n, 2 * n, nb, 2 * nb}):
            frame_ids[k] = all_ids[:k]
            frames[k] = subset_frames(source, all_ids[:k], data / f"frames-{k}")
            cocos[k] = make_cocos(source, coco_rle, all_ids[:k], data / f"frames-{k}")
    pairs = sorted(Path(args.data).glob("*.npz"))
    if any(c.startswith(("complete", "annotate")) for c in selected) and not pairs:
        sys.exit(f"no published pairs at {args.data}")
    pair_sets: dict[int, Path] = {}
    na = args.align_pairs

    def pair_set(k: int) -> Path:
        """A folder of k pairs: the published ones, then copies of them under other names."""
        if k not in pair_sets:
            files = [pairs[i % len(pairs)] for i in range(k)]
            out = data / f"pairs-{k}"
            out.mkdir()
            for i, f in enumerate(files):
                link_or_copy(f, out / (f.name if i < len(pairs) else f"{f.stem}-copy{i // len(pairs)}.npz"))
            pair_sets[k] = out
        return pair_sets[k]

    clusters: dict[int, Path] = {}
    if "evaluate" in selected:
        for k in (args.clusters, 2 * args.clusters):
            clusters[k] = data / f"clusters-{k}"
            run_timed(stbtools(after, "synth", "clusters", clusters[k], "--count", k), after.path)

    # ---- the cases
    cases: list[Case] = []
    for kind in ("poly", "rle", "rle-string", "colour"):
        if f"segment-{kind}" in selected:
            masks = lambda k, kind=kind: "colour" if kind == "colour" else cocos[k][kind]  # noqa: E731
            case = Case(
                f"segment-{kind}",
                "frame",
                (n, 2 * n),
                lambda tree, k, out, masks=masks: stbtools(tree, "segment", frames[k], out, "--masks", masks(k)),
                trees,
            )
            case.works = segment_work(frames[2 * n], frame_ids[2 * n], masks(2 * n))
            cases.append(case)
    if "o3d-chain" in selected:
        o3d = [sys.executable, os.path.abspath(__file__), "--o3d-chain"]
        cases.append(
            Case(
                "o3d-chain",
                "frame",
                (nb, 2 * nb),
                lambda tree, k, out: [*o3d, str(frames[k]), str(cocos[k]["poly"]), str(out)],
                [after],
            )
        )
    if "denoise" in selected:
        case = Case(
            "denoise", "frame", (n, 2 * n), lambda tree, k, out: stbtools(tree, "denoise", frames[k], out), trees
        )
        case.works = denoise_work(frames[2 * n], frame_ids[2 * n])
        cases.append(case)
    for method in ("learned", "template", "ellipsoid", "mirror", "none"):
        if f"complete-{method}" in selected:
            sizes = (len(pairs), 2 * len(pairs))
            case = Case(
                f"complete-{method}",
                "berry",
                sizes,
                lambda tree, k, out, m=method: stbtools(tree, "complete", pair_set(k), out, "--method", m),
                trees,
            )
            case.works = complete_work(method, pairs)
            cases.append(case)
    if "annotate-align" in selected:
        case = Case(
            "annotate-align",
            "berry",
            (na, 2 * na),
            lambda tree, k, out: stbtools(tree, "annotate", "align", pair_set(k), out, "--template", "default"),
            trees,
        )
        case.works = align_work(pairs[: 2 * na])
        cases.append(case)
    for name, what, k0, argv in (
        (
            "synth-scenes",
            "scene",
            args.scenes,
            lambda tree, k, out: stbtools(tree, "synth", "scenes", out, "--count", k),
        ),
        (
            "synth-clusters",
            "scene",
            args.clusters,
            lambda tree, k, out: stbtools(tree, "synth", "clusters", out, "--count", k),
        ),
        ("evaluate", "scene", args.clusters, lambda tree, k, out: stbtools(tree, "evaluate", clusters[k], out)),
    ):
        if name in selected:
            cases.append(Case(name, what, (k0, 2 * k0), argv, trees))
    for case in cases:  # every folder a command reads exists before the first timing
        for k in case.sizes:
            if case.name.startswith(("complete", "annotate")):
                pair_set(k)
        for w in case.works.values():
            w()  # warm-up

    startup: dict[tuple[str, str], Timing] = {}
    startup_cmds: list[tuple[str, Callable[[Tree], list[str]]]] = []
    if "startup" in selected:
        startup_cmds = [
            ("python -c pass", lambda tree: [sys.executable, "-c", "pass"]),
            ("python -c 'import numpy'", lambda tree: [sys.executable, "-c", "import numpy"]),
            ("python -c 'import torch'", lambda tree: [sys.executable, "-c", "import torch"]),
            ("stbtools --help", lambda tree: stbtools(tree, "--help")),
        ] + [
            (f"stbtools {c} --help", lambda tree, c=c: stbtools(tree, *c.split(), "--help"))
            for c in ("segment", "denoise", "complete", "annotate align", "synth scenes", "evaluate", "demo")
        ]

    # ---- rounds: start-up, then every case (its compute, then each tree and size), interleaved
    out_root = work / "out"
    for r in range(args.repeats):
        print(f"round {r + 1} of {args.repeats} ...", flush=True)
        for label, argv in startup_cmds:
            for tree in trees if not label.startswith("python") else [after]:
                wall, cpu = run_timed(argv(tree), tree.path, pythonpath=tree.pythonpath)
                startup.setdefault((label, tree.name), Timing()).add(wall, cpu)
        for case in cases:
            for name, w in case.works.items():
                case.compute.setdefault(name, Timing()).add(*time_work(w))
            for tree in case.trees:
                for k in case.sizes:
                    # Every checkout writes to the same path (then moved aside), so that paths
                    # written into the outputs compare equal.
                    out = fresh(out_root / case.name / "run")
                    case.timings.setdefault((tree.name, k), Timing()).add(
                        *run_timed(case.argv(tree, k, out), tree.path, pythonpath=tree.pythonpath)
                    )
                    if k == case.sizes[1]:
                        case.outputs[tree.name] = fresh(out_root / case.name / tree.name)
                        out.rename(case.outputs[tree.name])
    demo: dict[str, Timing] = {}
    if "demo" in selected:
        for r in range(args.demo_repeats):
            print(f"demo {r + 1} of {args.demo_repeats} (CPUs {ALL_CPUS}) ...", flush=True)
            for tree in trees:
                out = fresh(out_root / "demo" / "run")
                demo.setdefault(tree.name, Timing()).add(
                    *run_timed(stbtools(tree, "demo", out), tree.path, True, tree.pythonpath)
                )
                out.rename(fresh(out_root / "demo" / tree.name))

    # ---- report
    results: dict = {"trees": {t.name: str(t.path) for t in trees}, "cpus": cpus, "repeats": args.repeats}
    if startup:
        print(
            f"\nstart-up: whole process, s ({'median' if MEDIAN else 'least'} of {args.repeats}; wall, CPU in brackets)"
        )
        print(f"  {'command':<34}" + "".join(f"{t.name:>16}" for t in trees))
        for label, _ in startup_cmds:
            row = [startup.get((label, t.name)) for t in trees]
            print(
                f"  {label:<34}"
                + "".join(f"{pick(x, False):>9.2f} ({pick(x, True):.2f})" if x else f"{'':>16}" for x in row)
            )
            results.setdefault("startup", {})[label] = {
                t.name: {"wall_s": pick(x, False), "cpu_s": pick(x, True)} for t, x in zip(trees, row) if x
            }
    print(
        f"\nwhole commands on N and 2N samples ({'medians' if MEDIAN else 'the least'} of the rounds): fixed cost (s)"
        " and per sample (ms) from CPU time (wall in brackets);"
        "\ncompute = the algorithm in this process (CPU ms per sample); overhead = per sample - compute"
    )
    print(
        f"  {'command':<20}{'tree':<8}{'N':>5}{'t(N) s':>8}{'t(2N) s':>9}{'fixed s':>14}{'per sample ms':>20}"
        f"{'compute ms':>12}{'overhead/compute':>18}{'cores':>7}"
    )
    for case in cases:
        for tree in case.trees:
            t1, t2 = case.timings[tree.name, case.sizes[0]], case.timings[tree.name, case.sizes[1]]
            slope_ms, slope_wall_ms = 1000 * case.slope(tree.name, True), 1000 * case.slope(tree.name, False)
            compute = case.compute_s()
            ratio = "" if compute is None else f"{(slope_ms / 1000 - compute) / compute:.2f}"
            print(
                f"  {case.name:<20}{tree.name:<8}{case.sizes[0]:>5}{pick(t1, False):>8.2f}{pick(t2, False):>9.2f}"
                f"{case.fixed(tree.name, True):>7.2f} ({case.fixed(tree.name, False):.2f})"
                f"{slope_ms:>11.1f} ({slope_wall_ms:.1f})"
                f"{'' if compute is None else f'{1000 * compute:.1f}':>12}{ratio:>18}{(t1.cores + t2.cores) / 2:>7.2f}"
            )
            results.setdefault("commands", {}).setdefault(case.name, {})[tree.name] = {
                "sizes": case.sizes,
                "t_n_s": pick(t1, False),
                "t_2n_s": pick(t2, False),
                "fixed_cpu_s": case.fixed(tree.name, True),
                "fixed_wall_s": case.fixed(tree.name, False),
                "per_sample_cpu_ms": slope_ms,
                "per_sample_wall_ms": slope_wall_ms,
                "compute_cpu_ms": None if compute is None else 1000 * compute,
                "network_cpu_ms": None if case.compute_s("network") is None else 1000 * case.compute_s("network"),
            }
    for tree in trees if demo else []:
        t = demo[tree.name]
        print(
            f"  {'demo':<20}{tree.name:<8}{'':>5}{t.median:>8.2f}{'':>9}{'':>14}{'':>20}{'':>12}{'':>18}{t.cores:>7.2f}"
            f"  (CPU {t.cpu_median:.2f} s)"
        )
        results.setdefault("commands", {}).setdefault("demo", {})[tree.name] = {
            "t_s": t.median,
            "cpu_s": t.cpu_median,
            "cores": t.cores,
        }

    by_name = {c.name: c for c in cases}
    failed = False
    if len(trees) > 1:
        print("\nbefore / after: per sample and fixed cost (CPU time)")
        for case in cases:
            if len(case.trees) > 1:
                per = case.slope("before", True) / case.slope("after", True)
                fixed = case.fixed("before", True) / case.fixed("after", True)
                print(f"  {case.name:<20} per sample {per:>6.2f}x   fixed {fixed:>6.2f}x")
        if demo:
            print(f"  {'demo':<20} whole {demo['before'].median / demo['after'].median:>6.2f}x (wall)")
        print("\noutputs, after against before, byte for byte (manifest.json and batch-log.jsonl left out)")
        outputs = [(c.name, c.outputs) for c in cases if len(c.trees) > 1]
        if demo:
            outputs.append(("demo", {t.name: out_root / "demo" / t.name for t in trees}))
        for name, where in outputs:
            problems, timed = compare_outputs(where["after"], where["before"])
            count = sum(1 for p in where["after"].rglob("*") if p.is_file() and p.name not in VOLATILE)
            print(
                f"  {name:<20} {count:>5} files: {'identical' if not problems else f'{len(problems)} differ'}"
                + (f" ({len(timed)} JSON files differ only in timing fields {sorted(TIMING_KEYS)})" if timed else "")
            )
            for p in problems[:10]:
                print(f"      {p}")
            failed |= bool(problems)
            results.setdefault("identical", {})[name] = not problems

    print("\ntargets (CPU time of the commands and of the in-process compute, on the pinned core)")
    verdict = lambda ok: "PASS" if ok else "FAIL"  # noqa: E731
    if "segment-poly" in by_name:
        seg = by_name["segment-poly"]
        slope, compute = seg.slope("after", True), seg.compute_s() or float("nan")
        ok = slope - compute <= compute
        failed |= not ok
        print(
            f"  segment (COCO polygons): per-frame overhead {1000 * (slope - compute):.1f} ms beyond the compute "
            f"{1000 * compute:.1f} ms, at most the compute  {verdict(ok)}"
        )
        results["segment_overhead_ratio"] = (slope - compute) / compute
        if "o3d-chain" in by_name:
            base = by_name["o3d-chain"].slope("after", True)
            ratio = base / slope
            failed |= ratio < TARGET_SEGMENT_RATIO
            print(
                f"  segment (COCO polygons): {1000 * slope:.1f} ms per frame, the Open3D chain {1000 * base:.0f} ms: "
                f"{ratio:.1f}x, at least {TARGET_SEGMENT_RATIO:.0f}x  {verdict(ratio >= TARGET_SEGMENT_RATIO)}"
                f"  (wall: {by_name['o3d-chain'].slope('after', False) / seg.slope('after', False):.1f}x)"
            )
            results["segment_ratio"] = ratio
    if "complete-learned" in by_name:
        comp = by_name["complete-learned"]
        network = comp.compute_s("network") or float("nan")
        beyond = 1000 * (comp.slope("after", True) - network)
        whole_runs = comp.timings["after", len(pairs)]
        # CPU time, as every slope here: what the single-threaded command takes on the pinned core
        # when nothing else wants it (the wall time beside it also holds the other jobs' share).
        whole = pick(whole_runs, True)
        failed |= beyond > TARGET_COMPLETE_BEYOND_MS or whole > TARGET_COMPLETE_S
        print(
            f"  complete (learned): per berry beyond the network ({1000 * network:.1f} ms) {beyond:.1f} ms, "
            f"at most {TARGET_COMPLETE_BEYOND_MS:.0f} ms  {verdict(beyond <= TARGET_COMPLETE_BEYOND_MS)}"
        )
        print(
            f"  complete (learned): the whole command on the {len(pairs)} test pairs {whole:.2f} s CPU "
            f"(wall: median {whole_runs.median:.2f} s, least {whole_runs.best:.2f} s), "
            f"at most {TARGET_COMPLETE_S:.0f} s  {verdict(whole <= TARGET_COMPLETE_S)}"
        )
        results["complete_beyond_network_ms"], results["complete_67_s"] = beyond, whole
    if demo:
        whole, cpu = demo["after"].median, demo["after"].cpu_median
        failed |= whole > TARGET_DEMO_S
        print(
            f"  demo (defaults) on CPUs {ALL_CPUS}: {whole:.1f} s wall ({cpu:.1f} s CPU), at most "
            f"{TARGET_DEMO_S:.0f} s on idle cores  {verdict(whole <= TARGET_DEMO_S)}  (mind the load below)"
        )
    print(f"  (load average {os.getloadavg()[0]:.2f} at the end, on {os.cpu_count()} CPUs)")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    if not args.keep and not args.work:
        shutil.rmtree(work)
    return 1 if failed else 0


if __name__ == "__main__":
    if ARGS.o3d_chain:
        o3d_chain(*(Path(p) for p in ARGS.o3d_chain))
        sys.exit(0)
    sys.exit(main(ARGS))
