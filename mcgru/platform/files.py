"""Files that must survive a power loss or stay their owner's: `replace_synced` renames a written
file durably (the file synced first, its folder after), `create_private` and `write_private` make
files mode 0600 from their first byte on (stores, password databases, lock records)."""

from __future__ import annotations

import errno
import os
from pathlib import Path


def fsync(path: Path) -> None:
    """Flush a written file to the disk, so a rename never publishes a file still in the cache."""
    with open(path, "rb") as raw:
        os.fsync(raw.fileno())


def fsync_folder(folder: Path) -> None:
    """Flush a folder's entries to the disk, so a rename in it survives a power loss. A filesystem
    that cannot sync a folder (EINVAL, ENOTSUP: some network and FUSE ones) keeps what it keeps."""
    fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    except OSError as err:
        if err.errno not in (errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP):
            raise
    finally:
        os.close(fd)


def replace_synced(temporary: Path, path: Path) -> None:
    """Rename the written ``temporary`` over ``path`` durably: the file's data on the disk first
    (a power loss cannot leave ``path`` empty), then the folder's entry (nor undo the rename)."""
    fsync(temporary)
    os.replace(temporary, path)
    fsync_folder(path.parent)


def create_private(path: Path) -> None:
    """Create ``path`` empty, mode 0600, its folders as needed, unless it exists (it is then left
    as it is): a store, a database of password hashes or a study, its owner's only before anything
    writes into it (SQLite gives its journal the database's mode)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
    except FileExistsError:
        pass


def write_private(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` (its folders as needed), readable by its owner only from the
    first byte on, in one step: a temporary file of this process, renamed over ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    temporary.unlink(missing_ok=True)
    with os.fdopen(os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600), "w") as f:
        f.write(text)
    os.replace(temporary, path)
    return path
