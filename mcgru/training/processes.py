"""How a training spreads over the machine: processes, devices and the batch each one loads.

`data.batch_size` is the effective batch: the samples of one optimiser step, over all processes
(so a recipe's learning rate holds for any layout); each of the run's ``world_size`` processes
loads ``batch_size / world_size`` of them.

`trainer.devices: auto` (the default) on a CPU runs one DDP process per core (gloo, one torch
thread each: Lightning sets it), as many as keep at least `MIN_BATCH_PER_PROCESS` samples per
process; on a GPU it is one device, as Lightning's `devices=1`. Started as the `mcgru` command,
the processes are Lightning's `ddp` (the command is run again for each rank; a SIGTERM or Ctrl-C
reaches every rank); called from other Python code (a notebook, a test, a script's `train()`),
`ddp_spawn`, which needs no script to re-run. Measured on the
column's paper preset on 2 cores (README, "Both cores"): 2 processes x 1 thread at batch 16 each
ran an epoch in 12 s against 17 s for one process x 2 threads at batch 32, with the same
validation R² per epoch. Any explicit ``--devices`` / ``--strategy`` is passed to Lightning as
it is.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

from mcgru.config import TrainerConfig
from mcgru.platform.cores import usable_cores

MIN_BATCH_PER_PROCESS = 16
"""Fewest samples per process and step that the CPU layout splits a batch into: the compiled
scan works on blocks of 4 rows per thread, and a process's fixed costs per step (the head, the
optimiser, Python) grow in share as its batch shrinks."""


def _on_cpu(accelerator: str) -> bool:
    if accelerator == "auto":
        return not torch.cuda.is_available() and not (torch.backends.mps.is_available())
    return accelerator == "cpu"


def trainer_layout(trainer: TrainerConfig, batch_size: int) -> dict:
    """Lightning's ``accelerator``, ``devices`` and ``strategy`` for `trainer` (see the module
    docstring): "auto" devices resolved, everything else as given."""
    layout = {"accelerator": trainer.accelerator, "devices": trainer.devices, "strategy": trainer.strategy}
    if trainer.devices != "auto":
        return layout
    if not _on_cpu(trainer.accelerator):
        return {**layout, "devices": 1}
    processes = max(1, min(usable_cores(), batch_size // MIN_BATCH_PER_PROCESS))
    strategy = trainer.strategy
    if processes > 1 and strategy == "auto":
        strategy = "ddp" if started_as_mcgru() else "ddp_spawn"
    return {"accelerator": "cpu", "devices": processes, "strategy": strategy}


def started_as_mcgru() -> bool:
    """Whether this process is the `mcgru` command (its console script or ``python -m mcgru``),
    which Lightning's `ddp` can start again for the other ranks."""
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    if spec is not None:
        return spec.name in ("mcgru", "mcgru.__main__")
    return Path(sys.argv[0]).name == "mcgru"


def batch_per_process(batch_size: int, world_size: int) -> int:
    """Samples each of `world_size` processes loads per step.

    Raises:
        ValueError: `batch_size` is not a multiple of `world_size`.
    """
    if batch_size % world_size:
        raise ValueError(f"data.batch_size = {batch_size} is the batch of one optimiser step over all "
                         f"{world_size} processes and must be a multiple of that number "
                         f"(e.g. {batch_size // world_size * world_size or world_size})")
    return batch_size // world_size
