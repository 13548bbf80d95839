"""Capture conversion speed: 200 frames of 640x480 from a folder of pairs (and from a RealSense
.db3 recording) against just decoding and re-encoding the same PNGs with OpenCV, in the same run.

Target (issue 3): conversion takes at most 1.5x the baseline. Run by hand:

    .venv/bin/python bench/bench_capture.py [--frames 200] [--rounds 3] [--no-recording]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import single_core

ARGS = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ARGS.add_argument("--frames", type=int, default=200)
ARGS.add_argument("--rounds", type=int, default=3, help="timed rounds, interleaved; medians are compared")
ARGS.add_argument("--no-recording", action="store_true", help="skip the RealSense recording")
ARGS.add_argument("--no-pin", action="store_true")
ARGS = ARGS.parse_args()
single_core(not ARGS.no_pin)

import shutil
import statistics
import tempfile
import time

import cv2
import numpy as np

from stbtools.capture import capture_folder
from stbtools.io.frames import write_camera
from stbtools.types import Camera

cv2.setNumThreads(1)
TARGET = 1.5
CAMERA = Camera(640, 480, 612.0, 611.0, 314.0, 238.0, 1000.0)


def frame(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A camera-like frame: smooth structure plus sensor noise (PNG sizes like real captures)."""
    coarse = rng.uniform(0, 255, (30, 40, 3)).astype(np.float32)
    rgb = cv2.resize(coarse, (640, 480), interpolation=cv2.INTER_CUBIC) + rng.normal(0, 3, (480, 640, 3))
    surface = cv2.resize(rng.uniform(400, 1500, (6, 8)).astype(np.float32), (640, 480), interpolation=cv2.INTER_CUBIC)
    depth = surface + rng.normal(0, 2, (480, 640))
    depth[rng.uniform(size=(480, 640)) < 0.05] = 0
    return rgb.clip(0, 255).astype(np.uint8), depth.clip(0, 65535).astype(np.uint16)


def write_folder(root: Path, frames: list) -> None:
    write_camera(root / "camera.json", CAMERA)
    for k, (rgb, depth) in enumerate(frames):
        for sub, image in (("rgb", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)), ("depth", depth)):
            (root / sub).mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(root / sub / f"{k:06d}.png"), image)


def baseline(src: Path, out: Path) -> None:
    """Decode and re-encode the same PNGs with OpenCV, nothing else."""
    for sub in ("rgb", "depth"):
        (out / sub).mkdir(parents=True)
        for path in sorted((src / sub).glob("*.png")):
            cv2.imwrite(str(out / sub / path.name), cv2.imread(str(path), cv2.IMREAD_UNCHANGED))


def record(path: Path, frames: list) -> None:
    """A .db3 RealSense recording of ``frames`` (software device, registered depth, 1 mm)."""
    import pyrealsense2 as rs

    device = rs.software_device()
    sensors = [device.add_sensor("Depth"), device.add_sensor("Color")]
    intr = rs.intrinsics()
    intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = 640, 480, CAMERA.fx, CAMERA.fy, CAMERA.cx, CAMERA.cy
    intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
    profiles = []
    for sensor, kind, uid, bpp, fmt in (
        (sensors[0], rs.stream.depth, 0, 2, rs.format.z16),
        (sensors[1], rs.stream.color, 1, 3, rs.format.rgb8),
    ):
        stream = rs.video_stream()
        stream.type, stream.index, stream.uid, stream.width, stream.height = kind, 0, uid, 640, 480
        stream.fps, stream.bpp, stream.fmt, stream.intrinsics = 30, bpp, fmt, intr
        profiles.append(sensor.add_video_stream(stream))
    sensors[0].add_read_only_option(rs.option.depth_units, 0.001)
    extrinsics = rs.extrinsics()
    extrinsics.rotation, extrinsics.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0, 0, 0]
    profiles[0].register_extrinsics_to(profiles[1], extrinsics)
    recorder = rs.recorder(str(path), device)
    for sensor, profile in zip(sensors, profiles):
        sensor.open(profile)
        sensor.start(rs.frame_queue())
    for k, (rgb, depth) in enumerate(frames):
        for sensor, profile, image, bpp in ((sensors[0], profiles[0], depth, 2), (sensors[1], profiles[1], rgb, 3)):
            f = rs.software_video_frame()
            f.pixels, f.stride, f.bpp = image, 640 * bpp, bpp
            f.timestamp, f.domain, f.frame_number = k * 1000 / 30, rs.timestamp_domain.hardware_clock, k
            f.profile = profile.as_video_stream_profile()
            sensor.on_video_frame(f)
        time.sleep(0.01)
    for sensor in sensors:
        sensor.stop()
        sensor.close()
    del recorder


def main() -> int:
    rng = np.random.default_rng(0)
    frames = [frame(rng) for _ in range(ARGS.frames)]
    work = Path(tempfile.mkdtemp(prefix="bench-capture-", dir=Path(__file__).resolve().parents[1]))
    try:
        src = work / "src"
        write_folder(src, frames)
        sources = {"folder": src}
        if not ARGS.no_recording:
            record(work / "rec.db3", frames)
            sources["recording"] = work / "rec.db3"
        times: dict[str, list[float]] = {"baseline": [], **{k: [] for k in sources}}
        for r in range(ARGS.rounds):
            start = time.perf_counter()
            baseline(src, work / f"base-{r}")
            times["baseline"].append(time.perf_counter() - start)
            for name, path in sources.items():
                out = work / f"{name}-{r}"
                start = time.perf_counter()
                outcomes = capture_folder(path, out)
                times[name].append(time.perf_counter() - start)
                written = sum(o.status == "done" for o in outcomes)
                if written != ARGS.frames:
                    failed = [o.message for o in outcomes if o.status == "failed"]
                    print(f"{name}: wrote {written} of {ARGS.frames} frames ({failed})")
                    return 1
                for sub in ("rgb", "depth"):
                    shutil.rmtree(out / sub)
            shutil.rmtree(work / f"base-{r}")
        base = statistics.median(times["baseline"])
        print(
            f"{ARGS.frames} frames 640x480, {ARGS.rounds} rounds, {'pinned to one core' if not ARGS.no_pin else 'not pinned'}"
        )
        print(f"{'':<28} {'median s':>9} {'ms/frame':>9} {'ratio':>7}")
        print(f"{'OpenCV decode + re-encode':<28} {base:>9.2f} {1000 * base / ARGS.frames:>9.1f} {1.0:>7.2f}")
        ok = True
        for name in sources:
            t = statistics.median(times[name])
            ratio = t / base
            ok &= ratio <= TARGET
            print(
                f"{'convert ' + name:<28} {t:>9.2f} {1000 * t / ARGS.frames:>9.1f} {ratio:>7.2f}  "
                f"{'PASS' if ratio <= TARGET else 'FAIL'} (target <= {TARGET}x)"
            )
        return 0 if ok else 1
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
