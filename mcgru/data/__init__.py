"""Case configs, cached HDF5 datasets and the one LightningDataModule of every case.

`build_dataset` / `find_dataset` and the case definitions need no torch (``mcgru data`` stays
fast); `CaseDataModule` and `Scalers` are imported on first use.
"""

from mcgru.data.cache import build_dataset, find_dataset
from mcgru.data.cases import CASES, GROUND_MOTION_SETS, PRESETS, load_case

__all__ = ["CASES", "PRESETS", "GROUND_MOTION_SETS", "build_dataset", "find_dataset", "load_case",
           "CaseDataModule", "Scalers"]

_LAZY = {"CaseDataModule": "mcgru.data.datamodule", "Scalers": "mcgru.data.scaling"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
