"""Cache entries that snnctl wrote, told apart from files planted in a cache folder.

A cache folder (``ppo_cache_dir``) is shared between runs, sweeps and sometimes people, so a
file in it is not trusted for being there. :func:`write_entry` writes an entry atomically and
then, atomically too, its *record* beside it (``<entry>`` + :data:`RECORD_SUFFIX`): the
SHA-256 and size of exactly the bytes written. :func:`read_entry` returns an entry's bytes
only when they match their record; an entry without a record (planted, or left by a crash
between the two writes) or whose bytes differ from it (changed since) is ignored: logged,
and the caller makes the entry again. The bytes checked are the bytes returned (read once),
so nothing can change between the check and the use.

The record says that snnctl wrote these bytes, not who may write to the folder: someone who
can write both an entry and its record can still plant one. That is why a cached model is
also read like any file a user hands in (never unpickled, sizes checked) and re-serialised
from its weights rather than copied.
"""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path

from snnctl.common.io import (
    CheckpointError,
    atomic_write_bytes,
    atomic_write_json,
    read_user_file,
)

log = logging.getLogger("snnctl")

RECORD_SUFFIX = ".sha256.json"
"""An entry's record is its path plus this suffix."""
RECORD_FORMAT = "snnctl-cache-entry"
"""The record's ``"format"`` entry."""
RECORD_VERSION = 1
"""The record's format version."""
MAX_RECORD_BYTES = 4096
"""Largest record read (a record is about 150 bytes)."""


def record_path(entry: Path) -> Path:
    """The record of the cache entry ``entry``."""
    entry = Path(entry)
    return entry.with_name(entry.name + RECORD_SUFFIX)


def digest(data: bytes) -> str:
    """The hex SHA-256 of ``data``."""
    return hashlib.sha256(data).hexdigest()


def write_entry(entry: Path, data: bytes) -> Path:
    """Write the cache entry ``entry`` (atomically), then its record (atomically): the entry
    counts as snnctl's only once both are there. Returns ``entry``."""
    entry = Path(entry)
    record_path(entry).unlink(missing_ok=True)   # an old record never vouches for new bytes
    atomic_write_bytes(entry, data)
    atomic_write_json(record_path(entry), {"format": RECORD_FORMAT, "version": RECORD_VERSION,
                                           "sha256": digest(data), "bytes": len(data)})
    return entry


def read_entry(entry: Path, max_bytes: int) -> bytes | None:
    """The bytes of the cache entry ``entry`` if its record says snnctl wrote exactly them;
    None when there is no entry (silently) or when it is ignored (logged: no record, a
    record that is not one, other bytes than recorded, more than ``max_bytes``)."""
    entry = Path(entry)
    if not entry.is_file():
        return None
    problem = _verified_or_problem(entry, max_bytes)
    if isinstance(problem, bytes):
        return problem
    log.warning("cache: ignoring %s (%s); it is made again", entry, problem)
    return None


def _verified_or_problem(entry: Path, max_bytes: int) -> bytes | str:
    """The entry's bytes when they match their record, else what is wrong."""
    record_file = record_path(entry)
    if not record_file.is_file():
        return f"no {record_file.name}: not written by snnctl"
    try:
        record = json.loads(read_user_file(record_file, MAX_RECORD_BYTES).decode("utf-8"))
        data = read_user_file(entry, max_bytes)
    except CheckpointError as exc:
        return exc.problem
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):
        return f"{record_file.name} is not JSON"
    if not isinstance(record, dict) or record.get("format") != RECORD_FORMAT \
            or record.get("version") != RECORD_VERSION:
        return f"{record_file.name} is not snnctl's cache record"
    if record.get("sha256") != digest(data) or record.get("bytes") != len(data):
        return f"its bytes are not those {record_file.name} records (changed since snnctl " \
               f"wrote it)"
    return data

