"""Read a format-1 checkpoint's pickle as inert records, and numbers only from checked buffers.

A format-1 checkpoint (:mod:`snnctl.runs.migrate`) is a ``torch.save`` archive whose pickle
describes Python objects: snnctl's dataclasses, NumPy arrays, dtypes and generators, torch
tensors. Unpickling the usual way *builds* them: it calls what the file names and copies the
file's values into the objects' ``__dict__`` or ``__setstate__``, and an object that merely
holds the wrong attribute (an instance ``__array_interface__``) makes NumPy read any memory
address later. Nothing here builds any of them:

* :func:`read_archive` checks the file (the :data:`MAX_INPUT_BYTES` cap, a zip of stored
  members that pass their CRC-32, one ``data.pkl``) and finds its pickle and tensor storages.
* :func:`scan_pickle` walks the pickle's opcodes with :mod:`pickletools` (nothing is built):
  the globals it names, and whether it keeps to what ``torch.save`` writes (protocol
  :data:`LEGACY_PICKLE_PROTOCOL`, the opcodes of :data:`ALLOWED_OPCODES`, memo indices in
  order, at most :data:`MAX_PICKLE_OPS` opcodes, nothing after ``STOP``).
* :class:`RecordingUnpickler` unpickles it with every global the file may name replaced by an
  inert stand-in type (:func:`stand_ins`): "building" one only stores the arguments, the
  pickled state and the items as they are in a :class:`Record`, and a name outside the table
  is an error. No class of snnctl, NumPy or torch is ever called, and nothing from the file
  reaches a real object's ``__dict__`` or ``__setstate__``.
* :class:`LegacyReader` turns records into values: plain data (``None``, ``bool``, ``int``,
  ``float``, ``str``, lists, tuples, ``str``-keyed dicts), tagged dicts for snnctl's
  dataclasses (:mod:`snnctl.common.plaindata`, which then builds each through its own
  constructor and checks), NumPy arrays, scalars and torch tensors from byte buffers whose
  dtype (:data:`ARRAY_DTYPES`, numbers and bools only), shape and length are checked before
  anything is allocated (:data:`MAX_ARRAY_BYTES`), and generator states as plain dicts. All it
  builds together is bounded by the file's size (:data:`EXPANSION_FACTOR`) and by
  :data:`MAX_VALUES` and :data:`MAX_DEPTH`.

Anything that does not fit is a :class:`LegacyDataError` (a ``ValueError``) saying where.
"""

from __future__ import annotations

import dataclasses
import io
import pickle
import pickletools
import zipfile
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal, cast

import numpy as np
import torch

from snnctl.common import plaindata
from snnctl.common.io import TORCH_PICKLE, CheckpointError, torch_archive

MEBIBYTE = 2**20
"""Bytes in a MiB."""
MAX_INPUT_BYTES = 256 * MEBIBYTE
"""Largest format-1 file read (checked before it is read). A format-1 checkpoint holds the
trajectory so far inside its pickle: about 200 bytes a step for the plate, up to twice that
in protocol 2's text encoding of bytes, so a run of over half a million steps fits."""
MAX_ARRAY_BYTES = MAX_INPUT_BYTES
"""Largest array or tensor built from a file, checked from its dtype and shape before anything
is allocated (its bytes must also be in the file, so no genuine one is larger)."""
EXPANSION_FACTOR = 2
"""Arrays, tensors and strings built from a file hold at most this many times the file's bytes
(plus :data:`EXPANSION_SLACK_BYTES`): a pickle can refer to one buffer many times, and each
reference would otherwise be a new copy."""
EXPANSION_SLACK_BYTES = MEBIBYTE
"""Bytes always allowed on top of :data:`EXPANSION_FACTOR` times the file's size."""
MAX_VALUES = 1_000_000
"""Values (containers, numbers, strings, arrays) read from one file; shared references count
each time."""
MAX_DEPTH = 64
"""Deepest nesting of containers read (a genuine checkpoint nests about ten deep)."""
MAX_NDIM = 32
"""Most dimensions of an array or tensor."""
MAX_INT_BITS = 128
"""Widest integer read (a PCG64 state is 128 bits)."""
MAX_PICKLE_OPS = 2_000_000
"""Most opcodes in a format-1 pickle (a genuine one has tens of thousands at most: arrays are
one buffer each)."""
MAX_ARCHIVE_MEMBERS = 100_000
"""Most members of the zip archive (one per tensor storage, and a few more)."""
LEGACY_PICKLE_PROTOCOL = 2
"""The pickle protocol ``torch.save`` writes (``torch.serialization.DEFAULT_PROTOCOL``)."""

ALLOWED_OPCODES = frozenset({
    "PROTO", "STOP", "MARK", "POP", "POP_MARK", "NONE", "NEWTRUE", "NEWFALSE", "BININT",
    "BININT1", "BININT2", "LONG1", "LONG4", "BINFLOAT", "BINUNICODE", "EMPTY_TUPLE", "TUPLE",
    "TUPLE1", "TUPLE2", "TUPLE3", "EMPTY_LIST", "APPEND",
    "APPENDS", "EMPTY_DICT", "SETITEM", "SETITEMS", "BINPUT", "LONG_BINPUT", "BINGET",
    "LONG_BINGET", "GLOBAL", "REDUCE", "BUILD", "NEWOBJ", "BINPERSID",
})
"""The opcodes a protocol-2 pickle of ``torch.save`` is made of. Refused, among others: the
text opcodes of protocol 0 (``INST``, ``OBJ``, ``PERSID``, ``PUT``, ``GET``, strings), the
extension registry (``EXT1/2/4``), Python 2 strings (``BINSTRING``), and protocol 3-5
(``STACK_GLOBAL``, ``NEWOBJ_EX``, frames, sets, bytes, out-of-band buffers)."""
MEMO_PUTS = ("BINPUT", "LONG_BINPUT")
"""Opcodes that store into the memo (the pickler numbers them 0, 1, 2, ...)."""

# The globals of NumPy and torch a format-1 checkpoint names (NumPy 2 as numpy._core, NumPy 1
# as numpy.core).
RECONSTRUCT = ("numpy._core.multiarray._reconstruct", "numpy.core.multiarray._reconstruct")
"""``ndarray.__reduce__``'s function: ``_reconstruct(ndarray, (0,), b'b')``, then the state."""
SCALAR = ("numpy._core.multiarray.scalar", "numpy.core.multiarray.scalar")
"""A NumPy scalar: ``scalar(dtype, bytes)``."""
NDARRAY = "numpy.ndarray"
DTYPE = "numpy.dtype"
ENCODE = "_codecs.encode"
"""How protocol 2 pickles ``bytes``: ``_codecs.encode(str, "latin1")``."""
ORDERED_DICT = "collections.OrderedDict"
REBUILD_TENSOR = "torch._utils._rebuild_tensor_v2"
STORAGE_DTYPES = {
    "torch.FloatStorage": "f4", "torch.DoubleStorage": "f8", "torch.HalfStorage": "f2",
    "torch.LongStorage": "i8", "torch.IntStorage": "i4", "torch.ShortStorage": "i2",
    "torch.CharStorage": "i1", "torch.ByteStorage": "u1", "torch.BoolStorage": "b1",
}
"""Tensor storage classes (as ``torch.save`` names them) and the dtype of their elements."""
GENERATOR_CTOR = "numpy.random._pickle.__generator_ctor"
BIT_GENERATOR_CTOR = "numpy.random._pickle.__bit_generator_ctor"
SEED_SEQUENCE_CTOR = "numpy.random.bit_generator.__pyx_unpickle_SeedSequence"
SEED_SEQUENCE = "numpy.random.bit_generator.SeedSequence"
BIT_GENERATOR_CLASSES = {
    "numpy.random._pcg64.PCG64": "PCG64", "numpy.random._pcg64.PCG64DXSM": "PCG64DXSM",
    "numpy.random._mt19937.MT19937": "MT19937", "numpy.random._philox.Philox": "Philox",
    "numpy.random._sfc64.SFC64": "SFC64",
}
"""Bit generator classes (as pickled) and their names in ``bit_generator.state``."""
DATA_GLOBALS = (*RECONSTRUCT, *SCALAR, NDARRAY, DTYPE, ENCODE, ORDERED_DICT, REBUILD_TENSOR,
                *STORAGE_DTYPES, GENERATOR_CTOR, BIT_GENERATOR_CTOR, SEED_SEQUENCE_CTOR,
                SEED_SEQUENCE, *BIT_GENERATOR_CLASSES)
"""Every global of NumPy, torch and the standard library a format-1 checkpoint may name."""
TENSOR_GLOBALS = (ENCODE, ORDERED_DICT, REBUILD_TENSOR, *STORAGE_DTYPES)
"""The globals of a pickle of plain data and tensors (as format 2 is)."""

ARRAY_DTYPES = ("b1", "i1", "u1", "i2", "u2", "i4", "u4", "i8", "u8", "f2", "f4", "f8")
"""The dtypes an array or scalar may have (``numpy.dtype(code).str[1:]``): bools, integers
and floats. Never objects, strings, structured or datetime dtypes."""
BYTE_ORDERS = ("<", ">", "|", "=")
"""Byte orders a pickled dtype may give."""
DTYPE_STATE_VERSION = 3
"""The version of a plain dtype's pickled state ``(3, order, None, None, None, -1, -1, 0)``."""
ARRAY_STATE_VERSION = 1
"""The version of an array's pickled state ``(1, shape, dtype, is_fortran, bytes)``."""
LATIN1 = ("latin1", "latin-1")
"""The encoding protocol 2 pickles ``bytes`` with."""
STORAGE_PID = "storage"
"""First entry of the persistent id of a tensor storage."""


class LegacyDataError(ValueError):
    """Something in a format-1 file that the migration refuses; the message says where."""


# ----------------------------------------------------------------------------------------
# stand-ins
class Record:
    """An object a format-1 pickle describes, never built: what the pickle passed to its
    class or function (``args``), the state it set (``state``, once) and the items it added
    (``items``), kept as they are. A subclass per allowed global (:func:`stand_ins`) carries
    the global's name; it has no ``__dict__``, and no method that reads what it stores."""

    __slots__ = ("args", "state", "items", "built")
    name: ClassVar[str] = "record"
    """The pickled global (``module.qualname``) this record stands for."""
    args: tuple[Any, ...]
    state: Any
    items: list[tuple[Any, Any]]
    built: bool
    """The pickle gave it a state (``BUILD``)."""

    def __new__(cls, *args: Any) -> Record:
        self = object.__new__(cls)
        self.args = args
        self.state = None
        self.items = []
        self.built = False
        return self

    def __setstate__(self, state: Any) -> None:
        if self.built:
            raise pickle.UnpicklingError(f"a {self.name} is given its state twice")
        self.state, self.built = state, True

    def __setitem__(self, key: Any, value: Any) -> None:
        self.items.append((key, value))

    def __repr__(self) -> str:
        return f"<record of {self.name}>"


class PersistentRecord(Record):
    """A persistent id of the pickle (``torch.save``'s reference to a tensor storage)."""

    __slots__ = ()
    name: ClassVar[str] = "persistent id"


def stand_ins(names: Iterator[str] | tuple[str, ...] | list[str]) -> dict[str, type[Record]]:
    """One inert :class:`Record` type per allowed global name."""
    return {name: cast(type[Record], type(f"Record[{name}]", (Record,),
                                          {"__slots__": (), "name": name}))
            for name in names}


class RecordingUnpickler(pickle.Unpickler):
    """A restricted unpickler whose ``find_class`` returns the inert stand-in of an allowed
    global (and refuses any other), and whose persistent ids become records."""

    def __init__(self, data: bytes, allowed: Mapping[str, type[Record]]):
        super().__init__(io.BytesIO(data), fix_imports=False)
        self._allowed = allowed

    def find_class(self, module: str, name: str) -> Any:
        """The stand-in of ``module.name`` (never the object itself)."""
        key = f"{module}.{name}"
        if key not in self._allowed:
            raise pickle.UnpicklingError(f"it names {key}, which a format-1 checkpoint does "
                                         f"not hold")
        return self._allowed[key]

    def persistent_load(self, pid: Any) -> Any:
        """A record of the persistent id (checked when a tensor is built from it)."""
        return PersistentRecord(pid)


# ----------------------------------------------------------------------------------------
# the archive and its pickle
@dataclass(frozen=True)
class LegacyArchive:
    """The parts of a ``torch.save`` archive: its pickle and its tensor storages."""

    pickle: bytes
    storages: Mapping[str, bytes]
    """``data/<key>`` members by key."""
    byte_order: Literal["<", ">"]
    """The byte order of the storages."""
    size: int
    """Bytes of the file."""


def read_archive(raw: bytes, path: Path) -> LegacyArchive:
    """The pickle and storages of the ``torch.save`` file ``raw``, after the checks of
    :func:`snnctl.common.io.torch_archive`, stored (uncompressed) members only, one pickle;
    each failure a :class:`~snnctl.common.io.CheckpointError`."""
    if len(raw) > MAX_INPUT_BYTES:
        raise CheckpointError(path, f"{len(raw)} bytes, more than the {MAX_INPUT_BYTES} a "
                                    f"format-1 checkpoint may have (MAX_INPUT_BYTES)")
    if raw.count(b"PK\x01\x02") > MAX_ARCHIVE_MEMBERS:  # central directory entries, or more
        raise CheckpointError(path, f"more than {MAX_ARCHIVE_MEMBERS} archive members")
    try:
        infos = zipfile.ZipFile(io.BytesIO(raw)).infolist()
    except Exception:  # noqa: BLE001 - (torch_archive says what is wrong)
        infos = []
    packed = sorted({i.filename for i in infos if i.compress_type != zipfile.ZIP_STORED})
    if packed:
        raise CheckpointError(path, f"the archive members {packed[:3]} are compressed; "
                                    f"torch.save stores its members uncompressed")
    archive = torch_archive(raw, path)
    pickles = [n for n in archive.namelist()
               if n == TORCH_PICKLE or n.endswith("/" + TORCH_PICKLE)]
    if len(pickles) != 1:
        raise CheckpointError(path, f"the archive holds {len(pickles)} pickles ({TORCH_PICKLE})")
    prefix = pickles[0][:-len(TORCH_PICKLE)]
    try:
        storages = {n[len(prefix) + len("data/"):]: archive.read(n)
                    for n in archive.namelist() if n.startswith(prefix + "data/")}
        order = archive.read(prefix + "byteorder") \
            if prefix + "byteorder" in archive.namelist() else b"little"
        data = archive.read(pickles[0])
    except Exception as exc:  # noqa: BLE001 - a damaged header: zipfile raises many kinds
        raise CheckpointError(path, f"damaged: an archive member cannot be read "
                                    f"({type(exc).__name__}: {exc})") from None
    if order not in (b"little", b"big"):
        raise CheckpointError(path, f"its byteorder member says {order[:20]!r}")
    return LegacyArchive(pickle=data, storages=storages,
                         byte_order="<" if order == b"little" else ">", size=len(raw))


@dataclass(frozen=True)
class PickleScan:
    """What :func:`scan_pickle` found: the globals named, and the first problem (or None)."""

    names: tuple[str, ...]
    problem: str | None


def scan_pickle(data: bytes) -> PickleScan:
    """The globals the pickle ``data`` names (``module.name``), found by walking its opcodes
    (nothing is built), and the first way it departs from a pickle ``torch.save`` writes."""
    names: set[str] = set()
    problem: str | None = None
    puts = 0
    end = -1
    try:
        for count, (op, arg, pos) in enumerate(pickletools.genops(data), 1):
            if count > MAX_PICKLE_OPS:
                problem = problem or f"its pickle has more than {MAX_PICKLE_OPS} opcodes"
                break
            end = -1 if pos is None else pos
            if (count == 1) != (op.name == "PROTO") or (count == 1 and
                                                       arg != LEGACY_PICKLE_PROTOCOL):
                problem = problem or (f"its pickle is not protocol {LEGACY_PICKLE_PROTOCOL} "
                                      f"(opcode {count} is {op.name} {arg!r:.20})")
            if op.name not in ALLOWED_OPCODES:
                problem = problem or (f"its pickle uses the opcode {op.name} (byte {pos}), "
                                      f"which torch.save does not write")
            elif op.name == "GLOBAL":
                names.add(".".join(str(arg).split(" ", 1)))
            elif op.name in MEMO_PUTS:
                if arg != puts:
                    problem = problem or (f"its pickle stores memo entry {arg} where the "
                                          f"pickler stores {puts} (byte {pos})")
                puts += 1
    except (ValueError, TypeError, EOFError, UnicodeDecodeError, OverflowError) as exc:
        problem = problem or f"its pickle is damaged ({exc})"
    else:
        if problem is None and end != len(data) - 1:
            problem = f"its pickle has {len(data) - 1 - end} bytes after its end"
    return PickleScan(names=tuple(sorted(names)), problem=problem)


# ----------------------------------------------------------------------------------------
# records to values
class LegacyReader:
    """Turns the records of one unpickled format-1 file into values, within the file's
    budget (:data:`EXPANSION_FACTOR`, :data:`MAX_VALUES`, :data:`MAX_DEPTH`).

    ``dataclass_tags`` maps the pickled name of each allowed dataclass to its plain-data name
    (:data:`snnctl.common.plaindata.TAG`), ``kinds`` maps every allowed global to its
    stand-in type.
    """

    def __init__(self, archive: LegacyArchive, kinds: Mapping[str, type[Record]],
                 dataclass_tags: Mapping[str, str]):
        self._archive = archive
        self._kinds = kinds
        self._tags = dataclass_tags
        self._bytes_left = EXPANSION_FACTOR * archive.size + EXPANSION_SLACK_BYTES
        self._values_left = MAX_VALUES
        self._open: set[int] = set()

    # --- the budget
    def _spend(self, nbytes: int, where: str) -> None:
        if nbytes > self._bytes_left:
            raise LegacyDataError(f"{where}: the values built from the file would exceed "
                                  f"{EXPANSION_FACTOR} times its size")
        self._bytes_left -= nbytes

    def _visit(self, where: str, depth: int) -> None:
        self._values_left -= 1
        if self._values_left < 0:
            raise LegacyDataError(f"{where}: more than {MAX_VALUES} values")
        if depth > MAX_DEPTH:
            raise LegacyDataError(f"{where}: nested more than {MAX_DEPTH} deep")

    # --- what a record is
    def is_a(self, node: Any, *names: str) -> bool:
        """True if ``node`` is a record of one of the globals ``names``."""
        return isinstance(node, Record) and node.name in names

    def kind(self, name: str) -> type[Record]:
        """The stand-in type of the allowed global ``name``."""
        return self._kinds[name]

    def record(self, node: Any, names: tuple[str, ...], where: str) -> Record:
        """``node`` as a record of one of ``names``, or LegacyDataError."""
        if not self.is_a(node, *names):
            raise LegacyDataError(f"{where}: {describe(node)}, expected a {names[0]}")
        return cast(Record, node)

    def fields(self, node: Any, names: tuple[str, ...], where: str) -> dict[str, Any]:
        """The pickled ``__dict__`` of an object pickled the default way (``NEWOBJ`` without
        arguments, then its state): a dict with ``str`` keys, values as records."""
        rec = self.record(node, names, where)
        state = rec.state
        if rec.args or rec.items or not rec.built or not isinstance(state, dict) \
                or not all(isinstance(k, str) for k in state):
            raise LegacyDataError(f"{where}: a {rec.name} not pickled as its fields (a dict "
                                  f"of named values)")
        return state

    # --- plain data
    def plain(self, node: Any, where: str, depth: int = 0) -> Any:
        """``node`` as plain data: ``None``, ``bool``, ``int``, ``float``, ``str``, lists,
        tuples, ``str``-keyed dicts, tagged dicts of allowed dataclasses (their fields as
        plain data), NumPy arrays (:meth:`array`), scalars and tensors."""
        self._visit(where, depth)
        if node is None or isinstance(node, (bool, float)):
            return node
        if isinstance(node, int):
            return check_int(node, where)
        if isinstance(node, str):
            self._spend(len(node), where)
            return node
        if isinstance(node, (list, tuple, dict)) or self.is_a(node, ORDERED_DICT,
                                                               *self._tags):
            return self._container(node, where, depth)
        if self.is_a(node, *RECONSTRUCT):
            return self.array(node, where)
        if self.is_a(node, *SCALAR):
            return self.scalar(node, where)
        if self.is_a(node, REBUILD_TENSOR):
            return self.tensor(node, where)
        raise LegacyDataError(f"{where}: {describe(node)} where plain data is expected")

    def _container(self, node: Any, where: str, depth: int) -> Any:
        if id(node) in self._open:
            raise LegacyDataError(f"{where}: a container that holds itself")
        self._open.add(id(node))
        try:
            if isinstance(node, list):
                return [self.plain(v, f"{where}[{i}]", depth + 1) for i, v in enumerate(node)]
            if isinstance(node, tuple):
                return tuple(self.plain(v, f"{where}[{i}]", depth + 1)
                             for i, v in enumerate(node))
            if isinstance(node, dict):
                return self._dict(list(node.items()), where, depth)
            rec = cast(Record, node)
            if rec.name == ORDERED_DICT:
                if rec.args or not (rec.state is None or _only_metadata(rec.state)):
                    raise LegacyDataError(f"{where}: an OrderedDict with arguments or state")
                return self._dict(rec.items, where, depth)
            fields = self.fields(rec, (rec.name,), where)
            tag = self._tags[rec.name]
            cls = plaindata.registered_type(tag)
            known = {f.name for f in dataclasses.fields(cls) if f.init} if cls else set()
            unknown = sorted(set(fields) - known)
            if unknown:  # (before reading their values: the first thing wrong with the file)
                raise LegacyDataError(f"{where}: unknown field(s) {unknown[:8]} for {tag}")
            return {plaindata.TAG: tag, **self._dict(list(fields.items()), where, depth)}
        finally:
            self._open.discard(id(node))

    def _dict(self, items: list[tuple[Any, Any]], where: str, depth: int) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for key, value in items:
            if not isinstance(key, str) or key in plaindata.RESERVED:
                raise LegacyDataError(f"{where}: the key {describe(key)} (keys are strings, "
                                      f"not {list(plaindata.RESERVED)})")
            self._spend(len(key), where)
            out[key] = self.plain(value, f"{where}.{key}" if where else key, depth + 1)
        return out

    # --- numbers from buffers
    def raw_bytes(self, node: Any, where: str) -> bytes:
        """The bytes a pickle gave (``_codecs.encode(str, "latin1")`` in protocol 2)."""
        if isinstance(node, bytes):
            return node
        rec = self.record(node, (ENCODE,), where)
        ok = (len(rec.args) == 2 and isinstance(rec.args[0], str) and rec.args[1] in LATIN1
              and not rec.built and not rec.items)
        if not ok:
            raise LegacyDataError(f"{where}: {describe(node)}, expected bytes")
        self._spend(len(rec.args[0]), where)
        try:
            return cast(str, rec.args[0]).encode("latin-1")
        except UnicodeEncodeError:
            raise LegacyDataError(f"{where}: bytes given as text outside latin-1") from None

    def dtype(self, node: Any, where: str) -> np.dtype:
        """The dtype a pickled ``numpy.dtype`` describes: one of :data:`ARRAY_DTYPES`, in the
        byte order it gives; anything else (objects, strings, records, metadata) refused."""
        rec = self.record(node, (DTYPE,), where)
        args, state = rec.args, rec.state
        ok = (len(args) == 3 and isinstance(args[0], str) and args[0] in ARRAY_DTYPES
              and args[1] is False and args[2] is True and not rec.items
              and isinstance(state, tuple) and len(state) == 8
              and state[0] == DTYPE_STATE_VERSION and state[1] in BYTE_ORDERS
              and state[2:5] == (None, None, None) and state[5:] == (-1, -1, 0))
        if not ok:
            raise LegacyDataError(f"{where}: a dtype that is not one of {list(ARRAY_DTYPES)} "
                                  f"(numbers and bools only)")
        return np.dtype(args[0]).newbyteorder(state[1])

    def array(self, node: Any, where: str) -> np.ndarray:
        """A fresh array from a pickled ``ndarray`` (``_reconstruct`` and its state): dtype
        from :meth:`dtype`, shape of non-negative ints within :data:`MAX_ARRAY_BYTES`, and
        exactly ``prod(shape) * itemsize`` bytes, copied."""
        rec = self.record(node, RECONSTRUCT, where)
        args, state = rec.args, rec.state
        if len(args) != 3 or args[0] is not self.kind(NDARRAY) or args[1] != (0,) \
                or self.raw_bytes(args[2], where) != b"b" or rec.items:
            raise LegacyDataError(f"{where}: not an ndarray as NumPy pickles one")
        if not (isinstance(state, tuple) and len(state) == 5 and state[0] == ARRAY_STATE_VERSION
                and isinstance(state[3], bool)):
            raise LegacyDataError(f"{where}: an ndarray without the state (version, shape, "
                                  f"dtype, is_fortran, bytes)")
        dtype = self.dtype(state[2], f"{where} dtype")
        shape, count = checked_shape(state[1], dtype.itemsize, where)
        if not isinstance(state[4], (bytes, Record)):
            raise LegacyDataError(f"{where}: its data is {describe(state[4])}, not bytes")
        data = self.raw_bytes(state[4], where)
        if len(data) != count * dtype.itemsize:
            raise LegacyDataError(f"{where}: {len(data)} bytes of data for {count} "
                                  f"{dtype.str} elements ({count * dtype.itemsize} bytes)")
        self._spend(len(data), where)
        flat = checked_elements(np.frombuffer(data, dtype=dtype, count=count), where)
        out = flat.reshape(shape, order="F" if state[3] else "C")
        return np.array(out, dtype=dtype.newbyteorder("="), order="C", copy=True)

    def scalar(self, node: Any, where: str) -> bool | int | float:
        """The Python number of a pickled NumPy scalar (``scalar(dtype, bytes)``)."""
        rec = self.record(node, SCALAR, where)
        if len(rec.args) != 2 or rec.built or rec.items:
            raise LegacyDataError(f"{where}: not a NumPy scalar as NumPy pickles one")
        dtype = self.dtype(rec.args[0], f"{where} dtype")
        data = self.raw_bytes(rec.args[1], where)
        if len(data) != dtype.itemsize:
            raise LegacyDataError(f"{where}: {len(data)} bytes for a {dtype.str} scalar")
        value = checked_elements(np.frombuffer(data, dtype=dtype, count=1), where)[0].item()
        return cast("bool | int | float", value)

    def tensor(self, node: Any, where: str) -> torch.Tensor:
        """A fresh tensor from ``_rebuild_tensor_v2(storage, offset, size, stride, ...)``:
        the storage an archive member of an allowed storage type whose length is its element
        count times the item size, the view within it (checked index by index), copied."""
        rec = self.record(node, (REBUILD_TENSOR,), where)
        args = rec.args
        if rec.built or rec.items or len(args) not in (6, 7) \
                or not isinstance(args[4], bool) or not self._no_hooks(args[5]) \
                or (len(args) == 7 and args[6] not in (None, {})):
            raise LegacyDataError(f"{where}: not a tensor as torch.save pickles one")
        base = self._storage(args[0], where)
        offset = check_count(args[1], f"{where} storage offset")
        size, count = checked_shape(args[2], base.itemsize, where)
        stride = args[3]
        if not (isinstance(stride, tuple) and len(stride) == len(size)):
            raise LegacyDataError(f"{where}: stride {describe(stride)} for size {size}")
        steps = [check_count(s, f"{where} stride") for s in stride]
        last = offset + sum((n - 1) * s for n, s in zip(size, steps))
        if count and last >= base.size:
            raise LegacyDataError(f"{where}: its view reaches element {last} of a storage "
                                  f"of {base.size}")
        self._spend(count * base.itemsize, where)
        if steps == _contiguous_strides(size):
            values = base[offset:offset + count].reshape(size)
        else:  # a strided view: gathered element by element (numpy checks every index)
            self._spend(count * np.dtype(np.int64).itemsize, where)
            index = np.full((), offset, dtype=np.int64)
            for axis, (n, s) in enumerate(zip(size, steps)):
                shape = [1] * len(size)
                shape[axis] = n
                index = index + np.arange(n, dtype=np.int64).reshape(shape) * s
            values = base[np.broadcast_to(index, size).reshape(-1)].reshape(size)
        values = checked_elements(values, where)
        return torch.from_numpy(np.array(values, dtype=base.dtype.newbyteorder("="), order="C",
                                         copy=True))

    def _no_hooks(self, node: Any) -> bool:
        return self.is_a(node, ORDERED_DICT) and not cast(Record, node).args \
            and not cast(Record, node).items and not cast(Record, node).built

    def _storage(self, node: Any, where: str) -> np.ndarray:
        """The elements of the storage a persistent id names (no copy)."""
        pid = node.args[0] if isinstance(node, PersistentRecord) and len(node.args) == 1 \
            else None
        kinds = {self.kind(name): code for name, code in STORAGE_DTYPES.items()}
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == STORAGE_PID
                and isinstance(pid[1], type) and pid[1] in kinds and isinstance(pid[2], str)
                and isinstance(pid[3], str)):
            raise LegacyDataError(f"{where}: its storage is not a tensor storage of "
                                  f"{sorted(STORAGE_DTYPES)} that torch.save wrote")
        dtype = np.dtype(kinds[pid[1]]).newbyteorder(self._archive.byte_order)
        numel = check_count(pid[4], f"{where} storage size")
        data = self._archive.storages.get(pid[2])
        if data is None or len(data) != numel * dtype.itemsize:
            raise LegacyDataError(f"{where}: its storage {pid[2]!r:.20} is not an archive "
                                  f"member of {numel} {dtype.str} elements")
        return np.frombuffer(data, dtype=dtype, count=numel)

    # --- generators
    def generator_state(self, node: Any, where: str) -> dict[str, Any]:
        """The ``bit_generator.state`` of a pickled ``numpy.random.Generator`` as plain data
        (dicts, ints, the bit generator's name; arrays as tensors), for
        :func:`snnctl.physics.state_io.generator_from_data` to check and set."""
        rec = self.record(node, (GENERATOR_CTOR,), where)
        arg = rec.args[0] if len(rec.args) == 1 and not rec.items else None
        if self.is_a(arg, BIT_GENERATOR_CTOR) and not rec.built:  # NumPy 2: its bit generator
            state = self._bit_generator_state(cast(Record, arg), where)
        elif isinstance(arg, str) and rec.built:  # NumPy 1: the name, then the state
            state = rec.state
        else:
            raise LegacyDataError(f"{where}: not a NumPy generator as NumPy pickles one")
        return cast("dict[str, Any]", self._state_value(state, where, 0))

    def _bit_generator_state(self, bit: Record, where: str) -> Any:
        """The state dict a pickled bit generator was given (its seed sequence, which is
        not part of the stream's state, left out)."""
        named = bit.args[0] if len(bit.args) == 1 else None
        classes = {self.kind(n): name for n, name in BIT_GENERATOR_CLASSES.items()}
        name = classes.get(named) if isinstance(named, type) else named
        state = bit.state
        if isinstance(state, tuple) and len(state) == 2 \
                and (state[1] is None or self.is_a(state[1], SEED_SEQUENCE_CTOR)):
            state = state[0]
        if not (bit.built and not bit.items and isinstance(name, str)
                and isinstance(state, dict) and state.get("bit_generator") == name):
            raise LegacyDataError(f"{where}: not a NumPy bit generator as NumPy pickles one")
        return state

    def _state_value(self, node: Any, where: str, depth: int) -> Any:
        self._visit(where, depth)
        if isinstance(node, dict):
            out = {}
            for key, value in node.items():
                if not isinstance(key, str):
                    raise LegacyDataError(f"{where}: the key {describe(key)}")
                out[key] = self._state_value(value, f"{where}.{key}", depth + 1)
            return out
        if isinstance(node, int) and not isinstance(node, bool):
            return check_int(node, where)
        if isinstance(node, str):
            self._spend(len(node), where)
            return node
        if self.is_a(node, *RECONSTRUCT):
            return torch.from_numpy(self.array(node, where))
        raise LegacyDataError(f"{where}: {describe(node)} in a generator state")


def _only_metadata(state: Any) -> bool:
    """True for the state torch gives a ``state_dict()``'s OrderedDict (its ``_metadata``)."""
    return isinstance(state, dict) and set(state) <= {"_metadata"}


def _contiguous_strides(size: tuple[int, ...]) -> list[int]:
    """The strides (in elements) of a C-contiguous tensor of ``size``."""
    out, step = [], 1
    for n in reversed(size):
        out.append(step)
        step *= max(n, 1)
    return out[::-1]


def checked_elements(values: np.ndarray, where: str) -> np.ndarray:
    """``values``, if each element is a valid value of its dtype (a bool is byte 0 or 1)."""
    if values.dtype.kind == "b" and values.size and values.view(np.uint8).max() > 1:
        raise LegacyDataError(f"{where}: bools that are neither 0 nor 1")
    return values


def check_int(value: int, where: str) -> int:
    """``value`` if it has at most :data:`MAX_INT_BITS` bits, else LegacyDataError."""
    if value.bit_length() > MAX_INT_BITS:
        raise LegacyDataError(f"{where}: an integer of {value.bit_length()} bits (at most "
                              f"{MAX_INT_BITS})")
    return value


def check_count(value: Any, where: str) -> int:
    """``value`` as a non-negative ``int`` of at most :data:`MAX_INT_BITS` bits."""
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        raise LegacyDataError(f"{where}: {describe(value)}, expected an integer >= 0")
    return check_int(value, where)


def checked_shape(value: Any, itemsize: int, where: str) -> tuple[tuple[int, ...], int]:
    """(shape, element count) of a pickled shape: a tuple of at most :data:`MAX_NDIM`
    non-negative ints whose array of ``itemsize``-byte elements is within
    :data:`MAX_ARRAY_BYTES` — checked before anything is allocated."""
    if not isinstance(value, tuple) or len(value) > MAX_NDIM:
        raise LegacyDataError(f"{where}: shape {describe(value)}, expected a tuple of at most "
                              f"{MAX_NDIM} sizes")
    shape = tuple(check_count(n, f"{where} shape") for n in value)
    count = 1
    for n in shape:
        count *= n
    if count * itemsize > MAX_ARRAY_BYTES or any(n * itemsize > MAX_ARRAY_BYTES for n in shape):
        raise LegacyDataError(f"{where}: shape {shape[:MAX_NDIM]} of {itemsize}-byte "
                              f"elements is larger than {MAX_ARRAY_BYTES} bytes "
                              f"(MAX_ARRAY_BYTES); refused before allocating it")
    return shape, count


def describe(value: Any) -> str:
    """A short description of a value read from a file (its kind, never its contents'
    ``repr`` beyond a few characters of a scalar)."""
    if isinstance(value, Record):
        return f"a pickled {value.name}"
    if isinstance(value, type) and issubclass(value, Record):
        return f"the pickled global {value.name}"
    if value is None or isinstance(value, (bool, int, float)):
        text = repr(value)
        return text if len(text) <= 24 else text[:21] + "..."
    if isinstance(value, (str, bytes)):
        return f"a {type(value).__name__} of {len(value)}"
    if isinstance(value, (list, tuple, dict)):
        return f"a {type(value).__name__} of {len(value)}"
    return f"a {type(value).__name__}"
