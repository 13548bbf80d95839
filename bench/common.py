"""Shared set-up of the benchmarks: run on one core. Call before numpy, OpenCV or Open3D are imported."""

from __future__ import annotations

import os
import statistics
from dataclasses import dataclass, field


def single_core(pin: bool = True) -> None:
    """Limit BLAS/OpenMP pools to one thread and, with ``pin``, the process to one CPU: Open3D 0.20
    uses TBB, which ignores OMP_NUM_THREADS but respects the CPU affinity."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"
    if pin and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})


@dataclass
class Timing:
    """Wall and process CPU seconds of repeated runs of one thing."""

    wall: list[float] = field(default_factory=list)
    cpu: list[float] = field(default_factory=list)

    def add(self, wall: float, cpu: float) -> None:
        self.wall.append(wall)
        self.cpu.append(cpu)

    @property
    def median(self) -> float:
        return statistics.median(self.wall)

    @property
    def best(self) -> float:
        return min(self.wall)

    @property
    def cpu_median(self) -> float:
        """On a shared machine (cores < 1) closer to the work done than wall time."""
        return statistics.median(self.cpu)

    @property
    def cpu_best(self) -> float:
        return min(self.cpu)

    @property
    def cores(self) -> float:
        """Process CPU time over wall time: 1.00 means one core was used."""
        return sum(self.cpu) / max(sum(self.wall), 1e-9)
