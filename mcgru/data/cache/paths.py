"""Where datasets live and how their files are named; atomic writes of the small sidecars."""

from __future__ import annotations

import os
from pathlib import Path

from mcgru import home

DATA_DIR_ENV = "MCGRU_DATA_DIR"


def resolve_data_dir(data_dir: str | os.PathLike | None = None) -> Path:
    """``data_dir``, else ``$MCGRU_DATA_DIR``, else ``<home>/data`` (`mcgru.home.data_dir`)."""
    return Path(data_dir or os.environ.get(DATA_DIR_ENV) or home.data_dir())


def stem(case: str, preset: str, variant: str) -> str:
    """``<case>-<preset>[-<variant>]``: the name of a dataset without its hash."""
    return "-".join(part for part in (case, preset, variant) if part)


def sidecar(path: Path, suffix: str) -> Path:
    """``<file><suffix>`` next to a dataset (``.inputs``, ``.summary.json``, ``.parts``, ``.tmp``)."""
    return path.with_name(path.name + suffix)


def fsync(path: Path) -> None:
    """Flush a written file to the disk, so a rename never publishes a file still in the cache."""
    with open(path, "rb") as raw:
        os.fsync(raw.fileno())


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a per-process temporary file (readers may write it too)."""
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
