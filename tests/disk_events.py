"""What reaches the disk around a rename, for the tests of durable writes: every ``os.fsync`` and
``os.replace``, in order, and whether a file was synced, renamed and its folder synced in a row."""

from __future__ import annotations

import os
import stat


def record(monkeypatch) -> list[tuple[str, int]]:
    """[(what, inode)]: each os.fsync ("fsync file" / "fsync dir") and os.replace (its target's inode),
    appended as they happen while ``monkeypatch`` holds."""
    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append(("fsync dir" if stat.S_ISDIR(os.fstat(fd).st_mode) else "fsync file", os.fstat(fd).st_ino))
        real_fsync(fd)

    def replace(source, target, **kwargs):
        real_replace(source, target, **kwargs)
        events.append(("replace", os.stat(target).st_ino))

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    return events


def synced_in_order(events, path) -> bool:
    """The file ``path`` fsynced, renamed to its name at once, then its folder fsynced at once (a
    power loss after the rename cannot leave it empty, nor undo the rename); its last rename counts
    (inode numbers are reused)."""
    file, folder = path.stat().st_ino, path.parent.stat().st_ino
    renames = [i for i, event in enumerate(events) if event == ("replace", file)]
    return bool(renames) and events[renames[-1] - 1:renames[-1] + 2] == [
        ("fsync file", file), ("replace", file), ("fsync dir", folder)]
