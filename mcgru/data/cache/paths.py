"""Where datasets live and how their files are named; atomic writes of the small sidecars; the
one-line error of a write that failed (a full disk, a file-size limit, an unwritable folder)."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

from mcgru.platform import home
from mcgru.platform.files import replace_synced

DATA_DIR_ENV = "MCGRU_DATA_DIR"


def resolve_data_dir(data_dir: str | os.PathLike | None = None) -> Path:
    """``data_dir``, else ``$MCGRU_DATA_DIR``, else ``<home>/data`` (`mcgru.platform.home.data_dir`)."""
    return Path(data_dir or os.environ.get(DATA_DIR_ENV) or home.data_dir())


def stem(case: str, preset: str, variant: str) -> str:
    """``<case>-<preset>[-<variant>]``: the name of a dataset without its hash."""
    return "-".join(part for part in (case, preset, variant) if part)


def sidecar(path: Path, suffix: str) -> Path:
    """``<file><suffix>`` next to a dataset (``.inputs``, ``.summary.json``, ``.parts``, ``.tmp``)."""
    return path.with_name(path.name + suffix)


class WriteError(OSError):
    """A file of a dataset could not be written; the message is one line naming it and why."""


@contextlib.contextmanager
def writing(path: Path, what: str = "", then: str = "", partial: Path | None = None) -> Iterator[None]:
    """Turn an OSError raised inside into a `WriteError` "cannot write [<what> ]<path>: <why>[;
    <then>]" (``then``: what is kept and how to go on) and remove ``partial`` (the temporary
    file being written, if any): a failed write leaves no partial file taking space."""
    try:
        yield
    except WriteError:
        raise
    except OSError as err:
        if partial is not None:
            with contextlib.suppress(OSError):
                partial.unlink(missing_ok=True)
        why = os.strerror(err.errno) if err.errno else (str(err).splitlines() or [type(err).__name__])[0]
        raise WriteError(f"cannot write {what + ' ' if what else ''}{path}: {why}"
                         + (f"; {then}" if then else "")) from err


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a per-process temporary file (readers may write it too),
    synced before and after its rename (`replace_synced`)."""
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    with writing(path, partial=tmp):
        tmp.write_text(text)
        replace_synced(tmp, path)
