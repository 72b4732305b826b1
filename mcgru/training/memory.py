"""Memory that training frees is kept for the next step instead of going back to the system.

A training step of the paper's sizes allocates tens of tensors of 10-40 MB (the gates, states
and gradients of every layer over T = 1500 steps, [T, B, 3H] float32 is 37 MB at B = 32,
H = 64) and frees them at the end of the step. torch has no caching allocator on the CPU, and
glibc serves every block above its mmap threshold (at most 32 MB) with a fresh `mmap`, returned
by `munmap` on free: each step then touches fresh pages, and the page faults cost about as much
as the compiled recurrence itself (measured: a forward of the MC-GRU scan, T 1500, B 32, H 64,
76 ms with fresh outputs against 36 ms with reused ones), more with two threads (the faults
serialise on the process's address space). PyTorch's CPU performance guide recommends
jemalloc or tcmalloc for this; `keep_freed_memory` gets the same effect from glibc itself:
no mmap for blocks (`M_MMAP_MAX` 0) and no trimming of the heap's top (`M_TRIM_THRESHOLD`),
so a freed block is reused by the next step's allocation of the same size. The resident size
then stays at the step's peak, which a training reaches anyway.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

import lightning.pytorch as pl

_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
_KEEP_BYTES = 2**31 - 1
"""mallopt parameters (glibc's malloc.h) and the largest trim threshold it takes (2 GiB)."""


@functools.cache
def keep_freed_memory() -> bool:
    """Tune glibc's malloc of this process as the module docstring says; False (and nothing
    done) where the C library is not glibc. Idempotent."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
        libc.gnu_get_libc_version  # glibc only; musl and macOS have no such mallopt parameters
    except (OSError, AttributeError, TypeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, _KEEP_BYTES))


class KeepFreedMemory(pl.Callback):
    """`keep_freed_memory` in every process of a fit, the processes that `ddp_spawn` starts
    included (they do not run the caller's code before the fit)."""

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        keep_freed_memory()
