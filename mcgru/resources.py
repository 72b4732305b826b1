"""The files mcgru ships, found the same way in a checkout and in an installed wheel.

The repository's `configs/` folder (default training layers, case and structure tables, the
record split, the search space) is installed as the package `mcgru.configs` (pyproject.toml's
package-dir) and located here, through `importlib.resources`; no other module builds a path to
it. `CONFIG_DIR` is that folder on disk (tests point it at a copy). What users write, tuned
configs, lives in their working directory: `TUNED_DIR`.
"""

from __future__ import annotations

import importlib.resources
from pathlib import Path

import mcgru

CONFIG_DIR = Path(str(importlib.resources.files("mcgru.configs")))
"""The shipped configs (a folder on disk: mcgru is installed unzipped)."""

PACKAGE_DIR = Path(str(importlib.resources.files(mcgru)))
"""The installed `mcgru` package (its sources enter the dataset hash)."""

TUNED_DIR = Path("configs") / "tuned"
"""Where `mcgru tune` writes, and `--tuned` reads, `<case>-<model>.yaml` (relative to the working
directory: in a checkout this is the repository's configs/tuned)."""


def config_path(*parts: str) -> Path:
    """A shipped config file, e.g. ``config_path("cases", "linear.yaml")``."""
    return CONFIG_DIR.joinpath(*parts)
