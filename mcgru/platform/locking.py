"""Inter-process locks: one writer per dataset, one creator per local store.

A lock is a file (`filelock.FileLock`: ``flock`` on Unix, which Linux also maps onto NFS locks;
the Windows equivalent elsewhere) that stays in place after release, so every process locks the
same inode; never delete it by hand while a process may use it. The operating system releases
the lock of a process that dies, however it dies, so a dead holder's lock is taken over at once;
no timeout is involved. The holder writes who it is (pid, host, start time, command) to
``<lock>.owner`` (mode 0600, its command line masked: `mcgru.platform.masking.masked_command`,
so that ``--storage postgresql://user:pw@db/...`` leaves no password there) and removes it on
release: a waiter names the holder ("waiting for the build of X by pid N on host H"), and a
process that finds an owner record on acquiring knows that the previous holder died holding the
lock and says so.

No torch here: `mcgru data` imports this.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import logging
import os
import socket
import sys
from collections.abc import Iterator
from pathlib import Path

import filelock

from mcgru.platform import files, masking

logger = logging.getLogger(__name__)
QUIET_WAIT_S = 1.0
"""A wait shorter than this says nothing (and gives a new holder time to write its record)."""


def owner_path(lock: Path) -> Path:
    return lock.with_name(lock.name + ".owner")


def read_owner(lock: Path) -> dict | None:
    """The owner record of `lock` (pid, host, since, command), or None if there is none."""
    try:
        record = json.loads(owner_path(lock).read_text())
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) else None


def describe(owner: dict | None) -> str:
    """"pid N on host H (since T: command)", or "another process" without a record (the command
    masked again: a record of an older mcgru may hold it as it was typed)."""
    if not owner:
        return "another process"
    host = "" if owner.get("host") == socket.gethostname() else f" on host {owner.get('host')}"
    return masking.masked(f"pid {owner.get('pid')}{host} (since {owner.get('since')}: {owner.get('command')})")


def _write_record(lock: Path) -> None:
    """Write this process's owner record of `lock` (pid, host, since, its masked command line),
    readable by its owner only from the first byte on, in one step (a temporary file renamed)."""
    record = {"pid": os.getpid(), "host": socket.gethostname(),
              "since": datetime.datetime.now().isoformat(timespec="seconds"),
              "command": masking.masked_command([Path(sys.argv[0]).name, *sys.argv[1:]])[:300]}
    files.write_private(owner_path(lock), json.dumps(record))


@contextlib.contextmanager
def exclusive(lock: str | os.PathLike, what: str, *, log: logging.Logger = logger,
              level: int = logging.WARNING) -> Iterator[dict | None]:
    """Hold the inter-process lock file `lock` while doing `what` (e.g. "the build of X").

    If another process holds it for more than `QUIET_WAIT_S`, logs "waiting for <what> by pid
    N ..." once (at `level`) and waits as long as that process holds it (Ctrl-C stops waiting).
    Yields the owner record left by a previous holder that died holding the lock (None
    normally), so the caller can say it takes over.

    Raises:
        OSError: the lock file cannot be created or locked (e.g. a read-only directory, or a
            file system without locks), with the lock's path in the message.
    """
    lock = Path(lock)
    handle = filelock.FileLock(str(lock))
    try:
        try:
            handle.acquire(timeout=QUIET_WAIT_S, poll_interval=0.05)
        except filelock.Timeout:
            log.log(level, "waiting for %s by %s", masking.masked(what), describe(read_owner(lock)))
            handle.acquire(timeout=-1, poll_interval=0.1)
    except (OSError, NotImplementedError) as err:
        raise OSError(f"cannot lock {lock} for {what}: {err}") from err
    try:
        stale = read_owner(lock)
        _write_record(lock)
        yield stale
    finally:
        owner_path(lock).unlink(missing_ok=True)
        handle.release()
