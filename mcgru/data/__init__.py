"""Case configs, real ground motions and the cached HDF5 datasets of every case.

`build_dataset` / `find_dataset` and the case definitions need no torch (``mcgru data`` stays
fast); `Scalers` is imported on first use (the LightningDataModule is `mcgru.surrogate`'s).
"""

from mcgru.data.cache import build_dataset, find_dataset
from mcgru.data.cases import CASES, GROUND_MOTION_SETS, PRESETS, load_case

__all__ = ["CASES", "PRESETS", "GROUND_MOTION_SETS", "build_dataset", "find_dataset", "load_case",
           "Scalers"]

_LAZY = {"Scalers": "mcgru.data.scaling"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
