"""Atomic file writes, and safe reads of the files a user hands in.

Writes: a run's outputs and checkpoints are never left half written. Every writer writes to a
temporary file in the destination folder, flushes and fsyncs it, then renames it over the
destination (``os.replace`` is atomic on POSIX within one file system).

Reads: a checkpoint or model a user names is data, never code. :func:`read_user_file` and
:func:`safe_torch_load` read one with ``torch.load(weights_only=True)`` after checking that it
is an intact ``torch.save`` archive, and turn every way it can be wrong (missing, empty,
truncated, damaged, another kind of file, pickled objects) into one :class:`CheckpointError`
whose message is one line: ``checkpoint PATH: <what is wrong>``. :func:`torch_archive` makes
the archive checks alone (for a reader of its own, such as the format-1 migration's).

Sizes are checked before anything is allocated for them: :func:`read_user_file` reads at most
``max_bytes`` (:data:`MAX_USER_FILE_BYTES` unless the caller says less), and
:func:`safe_torch_load` checks the archive's directory against :class:`TorchArchiveLimits`
(only the members ``torch.save`` writes, all stored uncompressed, each within its size limit;
:mod:`snnctl.common.safezip`) before ``torch.load`` runs, and refuses a loaded tensor that
claims more elements than its stored bytes hold (a zero-stride view that would expand on its
first copy).
"""

from __future__ import annotations

import io
import json
import os
import pickle
import re
import stat
import struct
import tempfile
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Union

import numpy as np
import torch

from snnctl.common import safezip

PathLike = Union[str, "os.PathLike[str]"]


def atomic_write_bytes(path: PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    return _atomic(path, lambda f: f.write(data))


def atomic_write_text(path: PathLike, text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: PathLike, obj: Any) -> Path:
    """Write ``obj`` as indented JSON atomically."""
    return atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=_json_default)
                             + "\n")


def atomic_torch_save(path: PathLike, obj: Any) -> Path:
    """``torch.save`` to ``path`` atomically."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    return atomic_write_bytes(path, buf.getvalue())


# ----------------------------------------------------------------------------------------
# safe reads
class CheckpointError(ValueError):
    """A checkpoint or model file that snnctl refuses to load; the message says why, on one
    line: ``checkpoint PATH: <what is wrong>``."""

    def __init__(self, path: PathLike, problem: str):
        self.path = str(path)
        self.problem = one_line(problem)
        super().__init__(f"checkpoint {self.path}: {self.problem}")


class PickledObjectsError(CheckpointError):
    """The file's pickle names Python objects (classes, functions) to build on loading: it is
    not plain data and is never loaded. :attr:`names` lists them (``module.name``)."""

    def __init__(self, path: PathLike, names: list[str], what: str = ""):
        self.names = sorted(names)
        shown = ", ".join(self.names[:4]) + (", ..." if len(self.names) > 4 else "")
        super().__init__(path, f"{what}refused: it holds pickled Python objects ({shown}) "
                               f"that loading would build by running code named in the file; "
                               f"snnctl loads only plain data (tensors, numbers, strings, "
                               f"lists, dicts)")


def one_line(text: Any) -> str:
    """``text`` with every run of whitespace (newlines included) made one space."""
    return " ".join(str(text).split())


MAX_USER_FILE_BYTES = 2 << 30
"""Default largest file :func:`read_user_file` reads (2 GiB): the file is read into memory
whole (and a checkpoint's tensors are copied once more by ``torch.load``), so a file past it
is refused before a byte is read. snnctl's largest files, checkpoints of long training runs,
grow by about 0.2 kB per recorded step: 2 GiB is some ten million steps."""


def read_user_file(path: PathLike, max_bytes: int = MAX_USER_FILE_BYTES) -> bytes:
    """The bytes of a file the user named; a missing, unreadable or empty one, or one of more
    than ``max_bytes`` bytes (checked before reading, and while reading: a file that grows
    is cut off), is a :class:`CheckpointError`."""
    p = Path(path)
    if p.is_dir():
        raise CheckpointError(p, "is a folder, not a file")
    try:
        with open(p, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size > max_bytes:
                raise CheckpointError(p, f"is {size} bytes; files of at most {max_bytes} "
                                         f"bytes are read here")
            data = f.read(max_bytes + 1)
    except FileNotFoundError:
        raise CheckpointError(p, "no such file") from None
    except OSError as exc:
        raise CheckpointError(p, f"cannot be read ({exc.strerror or exc})") from None
    if len(data) > max_bytes:
        raise CheckpointError(p, f"grew past {max_bytes} bytes while it was read; refused")
    if not data:
        raise CheckpointError(p, "the file is empty (0 bytes)")
    return data


TORCH_PICKLE = "data.pkl"
"""Name of the pickle inside a ``torch.save`` archive (under the archive's top folder)."""
TORCH_TENSOR_MEMBER = re.compile(r"data/[0-9]{1,9}")
"""Members of a ``torch.save`` archive holding tensor storages (under its top folder)."""
TORCH_SMALL_MEMBERS = ("byteorder", "version", ".format_version", ".storage_alignment",
                       ".data/version", ".data/serialization_id")
"""The other members ``torch.save`` writes (under the archive's top folder): a few bytes each."""
TORCH_SMALL_MEMBER_BYTES = 1024
"""Largest :data:`TORCH_SMALL_MEMBERS` member (they hold a word or a 40-digit id)."""
TORCH_ARCHIVE_KIND = "a torch.save archive"
"""What refusals call a ``torch.save`` archive."""
MAX_TORCH_PICKLE_BYTES = 64 << 20
"""Default largest ``data.pkl`` (64 MiB): the pickle names the tensors and holds the plain
data around them (a run checkpoint's JSON text is some 20 kB)."""


@dataclass(frozen=True)
class TorchArchiveLimits:
    """Sizes a ``torch.save`` archive may have (bytes), checked before ``torch.load``."""

    max_pickle_bytes: int = MAX_TORCH_PICKLE_BYTES
    """Largest ``data.pkl``."""
    max_tensor_bytes: int = MAX_USER_FILE_BYTES
    """Largest tensor storage member (``data/N``)."""
    max_total_bytes: int = MAX_USER_FILE_BYTES
    """Largest archive (its bytes) and largest sum of its members' sizes."""


DEFAULT_TORCH_LIMITS = TorchArchiveLimits()
"""The limits of :func:`safe_torch_load` unless its caller gives tighter ones."""


def torch_archive(data: bytes, path: PathLike, what: str = "",
                  limits: TorchArchiveLimits = DEFAULT_TORCH_LIMITS) -> zipfile.ZipFile:
    """The zip archive ``data`` (read from ``path``) once it passed the checks of a
    ``torch.save`` file; nothing in it is decompressed or unpickled.

    Checked in this order, each failure a :class:`CheckpointError`: at most
    ``limits.max_total_bytes`` bytes; a zip archive (not truncated, not another kind of file)
    whose directory holds only what ``torch.save`` writes, under one top folder, every member
    stored (uncompressed) and within ``limits`` (an unknown or oversized member is refused by
    name); a ``data.pkl``; every member matching its CRC-32 (not changed or damaged since it
    was written). ``what`` (e.g. ``"policy.pth"``) prefixes the problem when the archive is a
    member of ``path``.
    """
    prefix = f"{what}: " if what else ""
    if len(data) > limits.max_total_bytes:
        raise CheckpointError(path, f"{prefix}is {len(data)} bytes; at most "
                                    f"{limits.max_total_bytes} are read here")
    archive: zipfile.ZipFile | None = None
    try:
        archive = safezip.parse_archive(data, TORCH_ARCHIVE_KIND)
    except safezip.NotAZip:
        pass
    except safezip.ZipRefused as exc:
        raise CheckpointError(path, f"{prefix}refused: {exc}") from None
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, ValueError, EOFError,
            NotImplementedError):  # (the last: a zip version zipfile does not read)
        pass
    if archive is None:
        raise CheckpointError(path, f"{prefix}not a checkpoint written by torch.save: not a "
                                    f"zip archive ({len(data)} bytes; truncated, or another "
                                    f"kind of file)")
    if not any(n == TORCH_PICKLE or n.endswith("/" + TORCH_PICKLE) for n in archive.namelist()):
        raise CheckpointError(path, f"{prefix}a zip archive, but not one written by torch.save "
                                    f"(no {TORCH_PICKLE})")
    try:
        safezip.check_members(archive, torch_archive_limits(data, limits))
    except safezip.ZipRefused as exc:
        raise CheckpointError(path, f"{prefix}refused: {exc}") from None
    bad = _failed_member(archive, data)
    if bad is not None:
        raise CheckpointError(path, f"{prefix}damaged: the archive member {bad!r} fails its "
                                    f"CRC-32 check (changed or corrupted since it was written)")
    return archive


def safe_torch_load(data: bytes, path: PathLike, what: str = "",
                    limits: TorchArchiveLimits = DEFAULT_TORCH_LIMITS) -> Any:
    """The plain data of the ``torch.save`` archive ``data`` (read from ``path``), on the CPU.

    The archive checks of :func:`torch_archive` first, then, each failure a
    :class:`CheckpointError`: a pickle of plain data only (``weights_only=True``: a pickle
    naming any class or function is refused, :class:`PickledObjectsError`, without building
    anything); and no tensor claiming more elements than its storage holds. ``what`` (e.g.
    ``"policy.pth"``) prefixes the problem when the archive is a member of ``path``.
    """
    prefix = f"{what}: " if what else ""
    torch_archive(data, path, what, limits)
    try:
        loaded = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        names = _pickled_globals(data)
        if names:
            raise PickledObjectsError(path, names, prefix) from None
        raise CheckpointError(path, f"{prefix}its pickle is damaged or not plain data "
                                    f"({_weights_only_reason(exc)})") from None
    except Exception as exc:  # noqa: BLE001 - any failure of a crafted file is a refusal
        raise CheckpointError(path, f"{prefix}unreadable by torch.load "
                                    f"({type(exc).__name__}: {one_line(exc)[:200]})") from None
    expanded = _expanded_tensor(loaded)
    if expanded is not None:
        raise CheckpointError(path, f"{prefix}refused: a tensor of shape {expanded} claims "
                                    f"more elements than its stored bytes hold (an expanded "
                                    f"view; torch.save never writes one)")
    return loaded


def torch_archive_limits(data: bytes, limits: TorchArchiveLimits) -> safezip.ArchiveLimits:
    """The :class:`~snnctl.common.safezip.ArchiveLimits` of a ``torch.save`` archive: its
    members all under the top folder of its first member (``torch.save`` writes
    ``<top>/data.pkl`` first), each one ``torch.save`` writes, stored."""
    top = _top_folder(data)

    def member_limit(name: str) -> int | None:
        folder, sep, rest = name.partition("/")
        if not sep or folder != top:
            return None
        if rest == TORCH_PICKLE:
            return limits.max_pickle_bytes
        if TORCH_TENSOR_MEMBER.fullmatch(rest):
            return limits.max_tensor_bytes
        return TORCH_SMALL_MEMBER_BYTES if rest in TORCH_SMALL_MEMBERS else None

    return safezip.ArchiveLimits(member_limit=member_limit, kind=TORCH_ARCHIVE_KIND,
                                 max_total_bytes=limits.max_total_bytes, stored_only=True)


def _top_folder(data: bytes) -> str:
    """The folder of the first local header's member name ("" when there is none)."""
    if data[:4] != _LOCAL_HEADER_MAGIC or len(data) < _LOCAL_HEADER_SIZE:
        return ""
    (name_len,) = struct.unpack_from("<H", data, 26)
    name = data[_LOCAL_HEADER_SIZE:_LOCAL_HEADER_SIZE + name_len].decode("utf-8", "replace")
    return name.partition("/")[0]


def _expanded_tensor(obj: Any) -> tuple[int, ...] | None:
    """The shape of the first tensor in the plain data ``obj`` (dicts, lists, tuples) that
    has more elements than its storage's bytes hold, or None."""
    stack = [obj]
    while stack:
        item = stack.pop()
        if isinstance(item, torch.Tensor):
            if item.numel() * item.element_size() > item.untyped_storage().nbytes():
                return tuple(item.shape)
        elif isinstance(item, dict):
            stack.extend(item.values())
        elif isinstance(item, (list, tuple)):
            stack.extend(item)
    return None


def _failed_member(archive: zipfile.ZipFile, data: bytes) -> str | None:
    """The first member of ``archive`` whose bytes fail their CRC-32, or None.

    Every member is stored (:func:`torch_archive_limits` refuses compressed ones), so each
    is checked in place on ``data``, nothing decompressed.
    """
    view = memoryview(data)
    for info in archive.infolist():
        start = info.header_offset
        header = bytes(view[start:start + _LOCAL_HEADER_SIZE])
        if len(header) < _LOCAL_HEADER_SIZE or header[:4] != _LOCAL_HEADER_MAGIC:
            return info.filename
        name_len, extra_len = struct.unpack("<HH", header[26:30])
        begin = start + _LOCAL_HEADER_SIZE + name_len + extra_len
        end = begin + info.file_size
        if end > len(data) or zlib.crc32(view[begin:end]) != info.CRC:
            return info.filename
    return None


_LOCAL_HEADER_SIZE = 30
"""Bytes of a zip local file header before its name and extra field."""
_LOCAL_HEADER_MAGIC = b"PK\x03\x04"
"""Signature of a zip local file header."""


def _pickled_globals(data: bytes) -> list[str]:
    """The ``module.name`` globals a torch archive's pickle refers to beyond plain data
    (read with :mod:`pickletools`-style scanning by torch; nothing is built)."""
    try:
        return list(torch.serialization.get_unsafe_globals_in_checkpoint(io.BytesIO(data)))
    except Exception:  # noqa: BLE001 - a damaged pickle: no names to report
        return []


def _weights_only_reason(exc: BaseException) -> str:
    """The part of torch's weights-only error that says what was wrong (its advice to load
    the file unsafely is left out)."""
    text = str(exc)
    marker = "WeightsUnpickler error:"
    if marker in text:
        text = text.split(marker, 1)[1].split("\n\n", 1)[0]
    else:
        text = text.splitlines()[-1] if text.strip() else type(exc).__name__
    return one_line(text)[:200]


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


FILE_MODE = 0o666
"""The mode a new file is created with before the user's umask applies (``open``'s)."""
TEMP_SUFFIX = ".tmp"
"""Suffix of the temporary file an atomic write renames into place."""


def file_mode() -> int:
    """The mode new files get here: :data:`FILE_MODE` less the process's umask (so outputs
    are as readable to the user's group as any file the user makes)."""
    mask = os.umask(0)
    os.umask(mask)
    return FILE_MODE & ~mask


def check_output_file(path: PathLike, force: bool = False) -> Path:
    """``path`` as a file snnctl may write: a new file in an existing folder, or (``force``) an
    existing regular file. Anything else is a ``ValueError`` naming it: a folder, a symbolic
    link (even to a regular file), a device, a FIFO or a socket is never replaced, and an
    existing file only with ``force``."""
    p = Path(path)
    try:
        st = os.lstat(p)
    except FileNotFoundError:
        st = None
    if st is not None:
        kind = ("a folder" if stat.S_ISDIR(st.st_mode) else
                "a symbolic link" if stat.S_ISLNK(st.st_mode) else
                None if stat.S_ISREG(st.st_mode) else
                "a FIFO" if stat.S_ISFIFO(st.st_mode) else
                "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode) else
                "not a regular file")
        if kind is not None:
            raise ValueError(f"output {p} is {kind}; only a regular file is written (give a "
                             f"new file name)")
        if not force:
            raise ValueError(f"output {p} already exists; pass --force (force=True) to "
                             f"overwrite it")
    if not p.parent.is_dir():
        raise ValueError(f"output {p} cannot be written: its folder {p.parent} does not exist")
    return p


def remove_stale_temps(folder: PathLike) -> list[Path]:
    """Remove the temporary files that atomic writes into ``folder`` (and its subfolders,
    symbolic links not followed) left behind when their process was killed mid-write
    (``.NAME.*.tmp``). Call it holding the folder's lock, so that no writer of its own is
    running. Returns the paths removed."""
    removed = []
    for root, _dirs, files in os.walk(folder):
        for name in files:
            if name.startswith(".") and name.endswith(TEMP_SUFFIX):
                path = Path(root) / name
                path.unlink(missing_ok=True)
                removed.append(path)
    return removed


def _atomic(path: PathLike, write: Callable[[Any], Any]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TEMP_SUFFIX, dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fchmod(f.fileno(), file_mode())   # (mkstemp's 0600 would hide it from the group)
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path
