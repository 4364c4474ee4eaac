"""Zip archives from outside, opened and read within limits.

Every zip snnctl reads from a file a user can hand in or plant — a PPO model (``.zip``), a
``torch.save`` checkpoint (``.pt``, a zip too), the weights inside a model, a run's spike
rasters (``.npz``) — goes through :func:`open_archive` and :func:`read_member`:

* Before anything is decompressed, the archive's own directory is checked: the number of
  members (from the end-of-central-directory record, before :mod:`zipfile` parses the
  directory), then each member: a name the caller knows (an unknown member is refused, by
  name), no duplicate names, no encryption, a known compression method, an uncompressed size
  (``file_size``) within the caller's limit for that name, a compression ratio within the
  caller's limit, and the declared sizes together within the caller's total.
* A member is read streamed, :data:`READ_CHUNK_BYTES` at a time, and the read stops as soon as
  it has produced more than the member's limit: a directory that lies about a member's size
  cannot make it inflate further (:mod:`zipfile` stops at the declared size and fails the
  CRC check besides; the hard limit does not depend on that).

Every refusal is a :class:`ZipRefused` (a ``ValueError``) with a one-line message; callers
prefix the file's path (``checkpoint PATH: ...``).
"""

from __future__ import annotations

import io
import struct
import zipfile
from collections.abc import Callable
from dataclasses import dataclass

READ_CHUNK_BYTES = 1 << 16
"""Bytes a streamed read asks the decompressor for at a time (64 KiB): a read that passes its
limit stops at most this far past it."""
MAX_COMPRESSION_RATIO = 100
"""Default largest ratio of a member's uncompressed to compressed size (for members of at
least :data:`RATIO_CHECK_MIN_BYTES`). What snnctl writes is stored (ratio 1) or deflated text
and float weights (ratio below 10); a deflated run of zeros, the usual zip bomb, has a ratio
near deflate's maximum of about 1030."""
RATIO_CHECK_MIN_BYTES = 1 << 20
"""Members declaring fewer uncompressed bytes than this (1 MiB) are not ratio-checked: whatever
their ratio, their size limit already bounds what they inflate to."""
DEFLATE_MAX_RATIO = 1032
"""Deflate's largest possible compression ratio: a limit at this value checks sizes only (for
members that are legitimately almost all zeros, e.g. sparse spike rasters)."""
MAX_MEMBERS = 10_000
"""Most members an archive may declare (snnctl's archives hold at most a few hundred): checked
from the end record before :mod:`zipfile` builds one object per directory entry."""
ALLOWED_METHODS = (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED)
"""Compression methods accepted (what ``torch.save``, SB3 and ``numpy.savez`` write)."""
_ENCRYPTED_FLAG = 0x1
"""General-purpose flag bit of an encrypted zip member."""
_EOCD_MAGIC = b"PK\x05\x06"
"""Signature of the zip end-of-central-directory record."""
_EOCD_SIZE = 22
"""Bytes of the end-of-central-directory record without its comment."""
_MAX_COMMENT = 0xFFFF
"""Longest archive comment (the end record is searched within this many bytes of the end)."""
_ZIP64_LOCATOR_MAGIC = b"PK\x06\x07"
"""Signature of the zip64 end-of-central-directory locator (just before the end record)."""
_ZIP64_LOCATOR_SIZE = 20
"""Bytes of the zip64 locator."""
_ZIP64_EOCD_MAGIC = b"PK\x06\x06"
"""Signature of the zip64 end-of-central-directory record."""
_ZIP64_MARK_16 = 0xFFFF
"""A 16-bit end-record field with this value is in the zip64 record."""


class ZipRefused(ValueError):
    """An archive or member refused before or while it was read (one-line message)."""


class NotAZip(ZipRefused):
    """The bytes have no zip end record: truncated, or another kind of file."""


@dataclass(frozen=True)
class ArchiveLimits:
    """What an archive may hold.

    ``member_limit(name)`` is the largest uncompressed size (bytes) of the member ``name``,
    or None for a name that does not belong in the archive (refused).
    """

    member_limit: Callable[[str], int | None]
    max_total_bytes: int
    """Largest sum of the members' declared uncompressed sizes, bytes."""
    kind: str
    """What the archive is, for messages ("a PPO model", "a torch.save archive")."""
    max_ratio: int = MAX_COMPRESSION_RATIO
    """Largest uncompressed/compressed ratio of a member of :data:`RATIO_CHECK_MIN_BYTES` or
    more."""
    stored_only: bool = False
    """Refuse compressed members (``torch.save`` stores every member uncompressed)."""


def table(limits: dict[str, int]) -> Callable[[str], int | None]:
    """A ``member_limit`` for archives whose members have fixed names."""
    return limits.get


def declared_members(data: bytes) -> int:
    """The member count the end-of-central-directory record of ``data`` declares (the zip64
    record's when the end record defers to it); :class:`ZipRefused` without an end record."""
    start = max(0, len(data) - _EOCD_SIZE - _MAX_COMMENT)
    at = data.rfind(_EOCD_MAGIC, start)
    if at < 0 or at + _EOCD_SIZE > len(data):
        raise NotAZip("not a zip archive (no end-of-central-directory record)")
    (count,) = struct.unpack_from("<H", data, at + 10)
    if count != _ZIP64_MARK_16:
        return int(count)
    loc = at - _ZIP64_LOCATOR_SIZE
    if loc < 0 or data[loc:loc + 4] != _ZIP64_LOCATOR_MAGIC:
        return int(count)
    (offset,) = struct.unpack_from("<Q", data, loc + 8)
    if offset + 40 > len(data) or data[offset:offset + 4] != _ZIP64_EOCD_MAGIC:
        raise NotAZip("not a zip archive (its zip64 end record is damaged)")
    (count64,) = struct.unpack_from("<Q", data, offset + 32)
    return int(count64)


def parse_archive(data: bytes, kind: str) -> zipfile.ZipFile:
    """The zip archive ``data`` (its directory parsed, nothing decompressed) once its end
    record declares at most :data:`MAX_MEMBERS` members; check its members next
    (:func:`check_members`). :class:`NotAZip` without an end record; :mod:`zipfile`'s own
    errors (``BadZipFile``, ...) for a damaged directory."""
    count = declared_members(data)
    if count > MAX_MEMBERS:
        raise ZipRefused(f"declares {count} members; {kind} has at most {MAX_MEMBERS}")
    return zipfile.ZipFile(io.BytesIO(data))


def open_archive(data: bytes, limits: ArchiveLimits) -> zipfile.ZipFile:
    """The zip archive ``data`` after :func:`parse_archive` and :func:`check_members`.

    :class:`ZipRefused` for what the limits refuse; :mod:`zipfile`'s own errors
    (``BadZipFile``, ...) for a damaged archive.
    """
    archive = parse_archive(data, limits.kind)
    check_members(archive, limits)
    return archive


def check_members(archive: zipfile.ZipFile, limits: ArchiveLimits) -> None:
    """Check every member of ``archive``'s directory against ``limits`` (nothing is
    decompressed); the first problem is a :class:`ZipRefused` naming the member."""
    seen: set[str] = set()
    total = 0
    for info in archive.infolist():
        name = info.filename
        if name in seen:
            raise ZipRefused(f"member {name!r} appears twice")
        seen.add(name)
        limit = limits.member_limit(name)
        if limit is None:
            raise ZipRefused(f"unknown member {name!r}: not part of {limits.kind}")
        if info.flag_bits & _ENCRYPTED_FLAG:
            raise ZipRefused(f"member {name!r} is encrypted")
        if info.compress_type not in ALLOWED_METHODS or (
                limits.stored_only and info.compress_type != zipfile.ZIP_STORED):
            allowed = "stored" if limits.stored_only else "stored or deflated"
            raise ZipRefused(f"member {name!r} uses compression method {info.compress_type}; "
                             f"{limits.kind} has {allowed} members only")
        if info.compress_type == zipfile.ZIP_STORED and info.compress_size != info.file_size:
            raise ZipRefused(f"member {name!r} is stored but declares {info.compress_size} "
                             f"bytes stored and {info.file_size} bytes uncompressed")
        if info.file_size > limit:
            raise ZipRefused(f"member {name!r} declares {info.file_size} bytes uncompressed; "
                             f"at most {limit} are allowed in {limits.kind}")
        if info.file_size >= RATIO_CHECK_MIN_BYTES \
                and info.file_size > limits.max_ratio * max(info.compress_size, 1):
            raise ZipRefused(f"member {name!r} inflates {info.compress_size} bytes to "
                             f"{info.file_size} (ratio over {limits.max_ratio}): a zip bomb, "
                             f"not {limits.kind}")
        total += info.file_size
        if total > limits.max_total_bytes:
            raise ZipRefused(f"its members declare more than {limits.max_total_bytes} bytes "
                             f"uncompressed together; at most that is allowed in "
                             f"{limits.kind}")


def read_member(archive: zipfile.ZipFile, name: str, max_bytes: int) -> bytes:
    """The bytes of member ``name``, decompressed :data:`READ_CHUNK_BYTES` at a time; a
    :class:`ZipRefused` as soon as more than ``max_bytes`` came out (whatever the directory
    declared). Damaged data raises :mod:`zipfile`'s errors (``BadZipFile`` for a bad CRC)."""
    parts: list[bytes] = []
    total = 0
    with archive.open(name) as stream:
        while True:
            chunk = stream.read(READ_CHUNK_BYTES)
            if not chunk:
                break
            total += len(chunk)
            if total > max_bytes:
                raise ZipRefused(f"member {name!r} inflates past {max_bytes} bytes (its "
                                 f"declared size is {archive.getinfo(name).file_size}); "
                                 f"refused")
            parts.append(chunk)
    return b"".join(parts)
