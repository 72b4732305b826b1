"""The config files: those mcgru ships, found the same way in a checkout and in an installed
wheel, and the user's own cases beside them.

The repository's `configs/` folder (default training layers, case and structure tables, the
record split, the search space) is installed as the package `mcgru.configs` (pyproject.toml's
package-dir) and located here, through `importlib.resources`; no other module builds a path to
a config. `CONFIG_DIR` is that folder on disk (tests point it at a copy). A user's own cases
live in folders of the same layout (``cases/``, ``structures/``, ``train/``, see
docs/adding-a-case.md): the ``configs/`` folder of the working directory and the folders of
``$MCGRU_CONFIG_PATH`` (`user_config_dirs`); they add files, a shipped file is never replaced.
What `mcgru tune` writes, tuned configs, is the user's too: in the home (`mcgru.platform.home.tuned_path`).
"""

from __future__ import annotations

import importlib.resources
import os
from pathlib import Path

import mcgru

CONFIG_DIR = Path(str(importlib.resources.files("mcgru.configs")))
"""The shipped configs (a folder on disk: mcgru is installed unzipped)."""

PACKAGE_DIR = Path(str(importlib.resources.files(mcgru)))
"""The installed `mcgru` package (its sources enter the dataset hash)."""

CONFIG_PATH_ENV = "MCGRU_CONFIG_PATH"
"""Environment variable: more folders of users' configs, separated by `os.pathsep`."""


def user_config_dirs() -> tuple[Path, ...]:
    """The users' config folders that exist: ``$MCGRU_CONFIG_PATH``'s, then ``./configs``."""
    listed = [Path(p) for p in os.environ.get(CONFIG_PATH_ENV, "").split(os.pathsep) if p]
    found = []
    for folder in (*listed, Path("configs")):
        if folder.is_dir() and folder.resolve() != CONFIG_DIR.resolve() and folder.resolve() not in found:
            found.append(folder.resolve())
    return tuple(found)


def config_path(*parts: str) -> Path:
    """A config file, e.g. ``config_path("cases", "linear.yaml")``: the shipped one, else the
    first users' folder's that has it, else the shipped path (which does not exist)."""
    for folder in (CONFIG_DIR, *user_config_dirs()):
        if folder.joinpath(*parts).exists():
            return folder.joinpath(*parts)
    return CONFIG_DIR.joinpath(*parts)


def config_files(folder: str) -> list[Path]:
    """The ``*.yaml`` files of a config folder (e.g. ``"cases"``) over the shipped and the users'
    config folders, one per name (the shipped one first)."""
    files: dict[str, Path] = {}
    for root in (CONFIG_DIR, *user_config_dirs()):
        for path in sorted(root.joinpath(folder).glob("*.yaml")):
            files.setdefault(path.name, path)
    return list(files.values())
