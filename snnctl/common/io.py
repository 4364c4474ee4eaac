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
"""

from __future__ import annotations

import io
import json
import os
import pickle
import struct
import tempfile
import zipfile
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any, Union

import numpy as np
import torch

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


def read_user_file(path: PathLike, limit: int | None = None) -> bytes:
    """The bytes of a file the user named; a missing, unreadable or empty one is a
    :class:`CheckpointError`, and so is one of more than ``limit`` bytes (if given: no more
    than ``limit + 1`` bytes are read, whatever the file claims or is)."""
    p = Path(path)
    if p.is_dir():
        raise CheckpointError(p, "is a folder, not a file")
    try:
        with p.open("rb") as f:
            data = f.read() if limit is None else f.read(limit + 1)
    except FileNotFoundError:
        raise CheckpointError(p, "no such file") from None
    except OSError as exc:
        raise CheckpointError(p, f"cannot be read ({exc.strerror or exc})") from None
    if not data:
        raise CheckpointError(p, "the file is empty (0 bytes)")
    if limit is not None and len(data) > limit:
        raise CheckpointError(p, f"larger than the {limit} bytes this file may have")
    return data


TORCH_PICKLE = "data.pkl"
"""Name of the pickle inside a ``torch.save`` archive (under the archive's top folder)."""


def torch_archive(data: bytes, path: PathLike, what: str = "") -> zipfile.ZipFile:
    """The zip archive ``data`` (read from ``path``) once it passed the checks of a
    ``torch.save`` file; nothing in it is unpickled.

    Checked in this order, each failure a :class:`CheckpointError`: a zip archive (not
    truncated, not another kind of file), with a ``data.pkl`` (written by ``torch.save``), and
    every member matching its CRC-32 (not changed or damaged since it was written). ``what``
    (e.g. ``"policy.pth"``) prefixes the problem when the archive is a member of ``path``.
    """
    prefix = f"{what}: " if what else ""
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, ValueError, EOFError,
            NotImplementedError):  # (the last: a zip version zipfile does not read)
        raise CheckpointError(path, f"{prefix}not a checkpoint written by torch.save: not a "
                                    f"zip archive ({len(data)} bytes; truncated, or another "
                                    f"kind of file)") from None
    if not any(n == TORCH_PICKLE or n.endswith("/" + TORCH_PICKLE) for n in archive.namelist()):
        raise CheckpointError(path, f"{prefix}a zip archive, but not one written by torch.save "
                                    f"(no {TORCH_PICKLE})")
    bad = _failed_member(archive, data)
    if bad is not None:
        raise CheckpointError(path, f"{prefix}damaged: the archive member {bad!r} fails its "
                                    f"CRC-32 check (changed or corrupted since it was written)")
    return archive


def safe_torch_load(data: bytes, path: PathLike, what: str = "") -> Any:
    """The plain data of the ``torch.save`` archive ``data`` (read from ``path``), on the CPU.

    The archive checks of :func:`torch_archive` first (each failure a
    :class:`CheckpointError`), then a pickle of plain data only (``weights_only=True``: a
    pickle naming any class or function is refused, :class:`PickledObjectsError`, without
    building anything). ``what`` (e.g. ``"policy.pth"``) prefixes the problem when the
    archive is a member of ``path``.
    """
    prefix = f"{what}: " if what else ""
    torch_archive(data, path, what)
    try:
        return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        names = _pickled_globals(data)
        if names:
            raise PickledObjectsError(path, names, prefix) from None
        raise CheckpointError(path, f"{prefix}its pickle is damaged or not plain data "
                                    f"({_weights_only_reason(exc)})") from None
    except Exception as exc:  # noqa: BLE001 - any failure of a crafted file is a refusal
        raise CheckpointError(path, f"{prefix}unreadable by torch.load "
                                    f"({type(exc).__name__}: {one_line(exc)[:200]})") from None


def _failed_member(archive: zipfile.ZipFile, data: bytes) -> str | None:
    """The first member of ``archive`` whose bytes fail their CRC-32, or None.

    Stored members (all of ``torch.save``'s) are checked in place on ``data``; compressed ones
    through :mod:`zipfile`, which checks the CRC as it reads.
    """
    view = memoryview(data)
    for info in archive.infolist():
        if info.compress_type != zipfile.ZIP_STORED:
            try:
                archive.read(info)
            except Exception:  # noqa: BLE001 - bad CRC, bad header, bad compressed stream
                return info.filename
            continue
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
