"""File locks: a cache entry's, held while it is made, so that parallel jobs make it once;
a run folder's, held for the life of its run, so that no second writer shares it."""

from __future__ import annotations

import fcntl
import logging
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

log = logging.getLogger("snnctl")

LOCK_SUFFIX = ".lock"
"""A cache entry's lock file is its path plus this suffix."""

@contextmanager
def cache_lock(path: Path | None) -> Iterator[None]:
    """Hold the lock of cache entry ``path`` (a file or folder; None: no cache, no lock).

    An exclusive ``flock`` on ``<path>.lock``: parallel jobs of a sweep (joblib, submitit on
    one machine) that need the same entry train it once. On a cluster the cache folder must
    be on a file system whose ``flock`` reaches every node (or jobs may train twice).
    """
    if path is None:
        yield
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_name(path.name + LOCK_SUFFIX), "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            log.info("waiting for another job that trains %s", path)
            fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


RUN_LOCK_FILE = ".snnctl.lock"
"""The lock file of a run folder (it holds the pid of the process that holds the lock)."""

_held: dict[Path, int] = {}
"""Run folders this process holds, and how many nested :func:`folder_lock` hold each."""


class FolderInUseError(ValueError):
    """Another process holds the run folder: one line naming the folder and the process."""


@contextmanager
def folder_lock(folder: Path) -> Iterator[None]:
    """Hold run folder ``folder`` (made if missing) for the life of the block: an exclusive,
    non-blocking ``flock`` on its :data:`RUN_LOCK_FILE`. Another process that holds it is a
    :class:`FolderInUseError` at once; a process that dies lets go of it with its file
    descriptors (no stale lock). Re-entrant within this process (a run inside a training
    phase of the same folder). On a cluster the folder's file system must support ``flock``
    across nodes for the lock to reach every node."""
    folder = Path(folder).resolve()
    if _held.get(folder):
        _held[folder] += 1
        try:
            yield
        finally:
            _held[folder] -= 1
        return
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / RUN_LOCK_FILE, "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "another process"
            raise FolderInUseError(f"run folder {folder} is in use by a running snnctl "
                                   f"(pid {holder}); wait for it to end, or choose another "
                                   f"hydra.run.dir") from None
        f.seek(0)
        f.truncate()
        f.write(str(os.getpid()))
        f.flush()
        _held[folder] = 1
        try:
            yield
        finally:
            del _held[folder]
            fcntl.flock(f, fcntl.LOCK_UN)


def folder_in_use(folder: Path) -> str | None:
    """The pid (as written) of the process holding run folder ``folder``, or None when no
    process does (or it has no lock file)."""
    path = Path(folder) / RUN_LOCK_FILE
    if Path(folder).resolve() in _held:
        return str(os.getpid())
    try:
        with open(path) as f:
            try:
                fcntl.flock(f, fcntl.LOCK_SH | fcntl.LOCK_NB)
            except BlockingIOError:
                return f.read().strip() or "?"
            fcntl.flock(f, fcntl.LOCK_UN)
    except OSError:
        return None
    return None
