"""Shared set-up of the benchmarks: run on one core. Call before numpy, OpenCV or Open3D are imported."""

from __future__ import annotations

import os


def single_core(pin: bool = True) -> None:
    """Limit BLAS/OpenMP pools to one thread and, with ``pin``, the process to one CPU: Open3D 0.20
    uses TBB, which ignores OMP_NUM_THREADS but respects the CPU affinity."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"
    if pin and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
