"""Batch scale-out: the same synthetic-scene batch with 1 and 2 local workers (target: 2 workers
at least 1.7x faster on 2 cores), and Dask's overhead per sample on a LocalCluster.

Run by hand: ``.venv/bin/python bench/bench_batch.py [--scenes 40]``. Threads are limited to one
per process (``single_core(pin=False)``: the workers need both cores, each uses one).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import single_core

single_core(pin=False)

from stbtools.batch import ExecutionConfig, OutputFolder, Sample, execution, run_batch
from stbtools.synth.dataset import SynthConfig, synthesize_folder


def timed_synth(root: Path, name: str, scenes: int, config: ExecutionConfig) -> float:
    with execution(config):
        start = time.perf_counter()
        outcomes = synthesize_folder(root / name, SynthConfig(count=scenes, seed=0)).outcomes
        elapsed = time.perf_counter() - start
    assert all(o.status == "done" for o in outcomes)
    return elapsed


def nothing(sample: Sample) -> list[str]:
    return []


def per_sample_overhead(root: Path, samples: int, config: ExecutionConfig) -> float:
    output = OutputFolder(root / f"empty-{time.time_ns()}", "bench", {})
    start = time.perf_counter()
    run_batch([Sample(f"{k:05d}", ()) for k in range(samples)], nothing, output, execution=config)
    return (time.perf_counter() - start) / samples


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument(
        "--scenes",
        type=int,
        default=40,
        help="synthetic scenes in the batch (default 40: fewer leave the pool start-up too large a share)",
    )
    parser.add_argument("--empty-samples", type=int, default=400)
    args = parser.parse_args()
    import distributed

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        timed_synth(root, "warm", 2, ExecutionConfig())  # imports and caches outside the timings
        one = timed_synth(root, "one", args.scenes, ExecutionConfig(workers=1))
        two = timed_synth(root, "two", args.scenes, ExecutionConfig(workers=2))
        identical = all(
            a.read_bytes() == (root / "two" / a.relative_to(root / "one")).read_bytes()
            for a in (root / "one").rglob("*")
            if a.is_file() and a.suffix != ".jsonl" and a.name != "manifest.json"
        )
        print(
            f"synth scenes x{args.scenes}: 1 worker {one:.2f} s, 2 workers {two:.2f} s: "
            f"speed-up {one / two:.2f}x (target >= 1.7x); identical outputs: {identical}"
        )
        with distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
        ) as cluster:
            dask = ExecutionConfig(dask_scheduler=cluster.scheduler_address)
            timed_synth(root, "dask-warm", 2, dask)
            on_dask = timed_synth(root, "dask", args.scenes, dask)
            serial = per_sample_overhead(root, args.empty_samples, ExecutionConfig())
            local = per_sample_overhead(root, args.empty_samples, ExecutionConfig(workers=2))
            remote = per_sample_overhead(root, args.empty_samples, dask)
        print(
            f"synth scenes x{args.scenes} on a 2-worker Dask LocalCluster: {on_dask:.2f} s "
            f"({one / on_dask:.2f}x of 1 worker)"
        )
        print(
            f"overhead per empty sample: in-process {1e3 * serial:.2f} ms, 2 local workers {1e3 * local:.2f} ms, "
            f"Dask {1e3 * remote:.2f} ms (Dask minus in-process: {1e3 * (remote - serial):.2f} ms)"
        )


if __name__ == "__main__":
    main()
