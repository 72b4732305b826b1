"""The CPU cores this process may run on: its affinity mask (a `taskset` or SLURM share), not
the machine's count. Torch-free, so the simulators' worker pools (`mcgru.simulate`) and the
training layout (`mcgru.training.processes`) count the same cores."""

from __future__ import annotations

import os


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity mask; the machine's count off Linux)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1
