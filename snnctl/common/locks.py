"""A file lock held while a cache entry is made, so that parallel jobs make it once."""

from __future__ import annotations

import fcntl
import logging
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
