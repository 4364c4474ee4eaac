"""File formats of a run folder: ``trajectory.csv`` and ``metrics.json``.

Written by the run folders (:mod:`snnctl.runs`), read by the plants' figures and the
comparison. Both writers are atomic (:mod:`snnctl.common.io`): a reader never sees a
half-written file.

``trajectory.csv``: one header line with the column names, then one row per control step.
The plant's standard columns (its kind's ``columns``, documented with the kind:
:mod:`snnctl.plants.plate`, :mod:`snnctl.plants.cartpole`) come first in that order, then any
extra columns (what the controller recorded), sorted by name. Floats are written with 17
significant digits (they read back bit for bit); the columns of :data:`INT_COLUMNS` as
integers and of :data:`BOOL_COLUMNS` as 0/1.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import re
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from snnctl.common import safezip
from snnctl.common.io import (
    PathLike,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    read_user_file,
)
from snnctl.metrics import META_KEYS

TRAJECTORY_FILE = "trajectory.csv"
"""Name of the per-step trajectory file in a run folder."""
METRICS_FILE = "metrics.json"
"""Name of the metrics file in a run folder (its presence makes a folder a run folder)."""
PLOTS_DIR = "plots"
"""Name of the per-run figure folder."""
HYDRA_DIR = ".hydra"
"""Hydra's record of the config and overrides in a run folder."""

RASTERS_FILE = "spike_rasters.npz"
"""The spike rasters a run logged to TensorBoard (NumPy ``.npz``, no pickle: one bool array
``s<step>_<population>`` (T, n) per raster and population)."""
RASTER_MEMBER = re.compile(r"s[0-9]{1,12}_[^/]{1,100}\.npy")
"""Name of a raster's member in :data:`RASTERS_FILE` (``numpy.savez`` adds ``.npy``)."""
MAX_RASTER_BYTES = 64 << 20
"""Largest raster array read (bytes of its ``.npy``: one bool per network step and neuron; a
decision's raster is some 10 kB), 64 MiB."""
MAX_RASTERS_BYTES = 512 << 20
"""Largest :data:`RASTERS_FILE` read, and largest sum of its arrays, 512 MiB."""
RASTER_LIMITS = safezip.ArchiveLimits(
    member_limit=lambda name: MAX_RASTER_BYTES if RASTER_MEMBER.fullmatch(name) else None,
    max_total_bytes=MAX_RASTERS_BYTES, kind="a spike-raster file",
    max_ratio=safezip.DEFLATE_MAX_RATIO)
"""What :func:`read_rasters` accepts: raster arrays only, each within its size (sparse spikes
deflate almost as well as zeros, so only the sizes bound them)."""
NPY_VERSIONS = ((1, 0), (2, 0))
"""``.npy`` format versions read (numpy writes 1.0, or 2.0 for a header past 64 kB)."""
INT_COLUMNS = ("step", "episode", "env", "state", "state_x", "state_y", "action")
"""Columns stored as integers."""
BOOL_COLUMNS = ("in_target", "predicted", "failed", "done", "decided")
"""Columns stored as 0/1 and read back as bool."""
FLOAT_FORMAT = "%.17g"
"""printf format of float cells: 17 significant digits round-trip an IEEE double exactly."""


def _column_array(name: str, values: Any) -> np.ndarray:
    a = np.asarray(values)
    if a.ndim != 1:
        raise ValueError(f"column {name!r} must be 1-D (N,); got shape {a.shape}")
    if name in BOOL_COLUMNS:
        if a.dtype != bool and not np.isin(a, (0, 1)).all():
            raise ValueError(f"column {name!r} must hold booleans (or 0/1)")
        return a.astype(bool)
    if name in INT_COLUMNS:
        if a.dtype.kind not in "iu" and a.size and not np.all(np.equal(np.mod(a, 1), 0)):
            raise ValueError(f"column {name!r} must hold integers")
        return a.astype(np.int64)
    if a.dtype.kind not in "biuf":
        raise ValueError(f"column {name!r} must be numeric; got dtype {a.dtype}")
    return a.astype(np.float64)


def _format(name: str, a: np.ndarray) -> np.ndarray:
    if name in BOOL_COLUMNS:
        return np.where(a, "1", "0")
    if name in INT_COLUMNS:
        return a.astype(str)
    return np.char.mod(FLOAT_FORMAT, a)


def write_trajectory_csv(path: PathLike, columns: Mapping[str, Any],
                         required: tuple[str, ...] = ()) -> Path:
    """Write ``trajectory.csv`` atomically from a dict of equal-length 1-D columns.

    Every name of ``required`` (the plant's standard columns) must be present and comes
    first; extra numeric columns are written after them, sorted by name.
    Raises ``ValueError`` naming a missing, malformed or wrong-length column. Returns the
    path.
    """
    missing = [c for c in required if c not in columns]
    if missing:
        raise ValueError(f"trajectory lacks column(s) {missing}; required: {list(required)}")
    for name in columns:
        if not isinstance(name, str) or not name or any(ch in name for ch in ',\n\r"'):
            raise ValueError(f"column name {name!r} must be a non-empty string without "
                             f"commas, quotes or newlines")
    names = list(required) + sorted(set(columns) - set(required))
    arrays = {n: _column_array(n, columns[n]) for n in names}
    lengths = {n: a.shape[0] for n, a in arrays.items()}
    if len(set(lengths.values())) != 1:
        raise ValueError(f"trajectory columns have unequal lengths: {lengths}")
    n_rows = lengths[names[0]]
    lines = [",".join(names)]
    if n_rows:
        cells = [_format(n, arrays[n]) for n in names]
        table = np.stack(cells, axis=1)
        lines.extend(",".join(row) for row in table.tolist())
    return atomic_write_text(path, "\n".join(lines) + "\n")


def read_trajectory_csv(path: PathLike, required: tuple[str, ...] = ()
                        ) -> dict[str, np.ndarray]:
    """Read ``trajectory.csv`` into ``{column: (N,) array}`` (file column order).

    Integer columns come back as int64, boolean ones as bool, the rest as float64. Raises
    ``ValueError`` for a missing ``required`` column, a ragged row or
    a non-numeric cell, and ``FileNotFoundError`` if the file does not exist.
    """
    path = Path(path)
    text = path.read_text(encoding="utf-8")
    rows = list(csv.reader(io.StringIO(text)))
    if not rows:
        raise ValueError(f"{path}: empty file (no header)")
    header = rows[0]
    missing = [c for c in required if c not in header]
    if missing:
        raise ValueError(f"{path}: header lacks column(s) {missing}")
    if len(set(header)) != len(header):
        raise ValueError(f"{path}: duplicate column names in header {header}")
    body = [r for r in rows[1:] if r]
    for i, r in enumerate(body):
        if len(r) != len(header):
            raise ValueError(f"{path}: row {i + 2} has {len(r)} cells, header has "
                             f"{len(header)}")
    try:
        table = np.array(body, dtype=np.float64).reshape(len(body), len(header))
    except ValueError as exc:
        raise ValueError(f"{path}: non-numeric cell ({exc})") from None
    out: dict[str, np.ndarray] = {}
    for k, name in enumerate(header):
        col = table[:, k]
        if name in BOOL_COLUMNS:
            out[name] = col != 0
        elif name in INT_COLUMNS:
            out[name] = col.astype(np.int64)
        else:
            out[name] = col
    return out


def _sanitise(obj: Any) -> Any:
    """JSON-able copy: NaN/inf -> None, numpy scalars/arrays -> Python, tuples -> lists."""
    if isinstance(obj, Mapping):
        return {str(k): _sanitise(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_sanitise(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _sanitise(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_metrics_json(path: PathLike, metrics: Mapping[str, Any],
                       required: tuple[str, ...] = ()) -> Path:
    """Write ``metrics.json`` atomically (NaN/inf become ``null``).

    Every key of ``required`` (the plant's ``metric_keys``) must be present, except in an
    incomplete run (``completed`` False, which must be given, with ``seed``,
    ``controller``, ``mode``): its missing metrics are written as ``null``. Raises
    ``ValueError`` naming the missing keys otherwise.
    """
    body = dict(metrics)
    if body.get("completed") is False:
        lacking_meta = [k for k in META_KEYS if k not in body]
        if lacking_meta:
            raise ValueError(f"metrics lack key(s) {lacking_meta}")
        for key in required:
            body.setdefault(key, None)
    missing = [k for k in required if k not in body]
    if missing:
        raise ValueError(f"metrics lack key(s) {missing}")
    return atomic_write_json(path, _sanitise(body))


def read_metrics_json(path: PathLike, required: tuple[str, ...] = ()
                      ) -> dict[str, Any]:
    """Read ``metrics.json``. Raises ``ValueError`` if it is not valid JSON, not an object, or
    lacks a ``required`` key; ``FileNotFoundError`` if it does not
    exist."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: top level must be a JSON object, got {type(data).__name__}")
    missing = [k for k in required if k not in data]
    if missing:
        raise ValueError(f"{path}: lacks key(s) {missing}")
    return data


# ----------------------------------------------------------------------------------------
# snapshots of a training
SNAPSHOTS_DIR = "snapshots"
"""Sub-folder of a training (entry or run folder) holding one folder per snapshot."""
SNAPSHOT_RECORD = "snapshot.json"
"""A snapshot's record: controller, seed, budget, env steps trained, training wall time."""

@dataclass(frozen=True)
class Snapshot:
    """One snapshot of a training (the contents of :data:`SNAPSHOT_RECORD`) and its folder."""

    controller: str
    seed: int
    """The training seed."""
    budget: int
    """The env steps asked for."""
    env_steps: int
    """The env steps trained up to this snapshot, summed over all training plates."""
    wall_s: float
    """Training wall time up to this snapshot, s."""
    path: Path
    """The snapshot's folder (``checkpoint=`` it)."""

    def record(self) -> dict[str, Any]:
        return {k: v for k, v in dataclasses.asdict(self).items() if k != "path"}


def snapshot_dir(root: Path, budget: int) -> Path:
    """The folder of the snapshot at ``budget`` of the training in ``root``."""
    return Path(root) / SNAPSHOTS_DIR / str(int(budget))


def write_snapshot_record(folder: Path, *, controller: str, seed: int, budget: int,
                          env_steps: int, wall_s: float) -> Path:
    """Write ``folder/snapshot.json`` atomically."""
    return atomic_write_json(Path(folder) / SNAPSHOT_RECORD, {
        "controller": controller, "seed": int(seed), "budget": int(budget),
        "env_steps": int(env_steps), "wall_s": float(wall_s)})


def read_snapshot(folder: Path) -> Snapshot | None:
    """The snapshot in ``folder`` (None: no readable, well-formed record)."""
    path = Path(folder) / SNAPSHOT_RECORD
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        return Snapshot(controller=str(data["controller"]), seed=_int(data["seed"]),
                        budget=_int(data["budget"]), env_steps=_int(data["env_steps"]),
                        wall_s=float(data["wall_s"]), path=Path(folder))
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _int(v: Any) -> int:
    if not isinstance(v, int) or isinstance(v, bool):
        raise TypeError(f"{v!r} is not an integer")
    return v


def write_rasters(path: PathLike, rasters: Mapping[int, Mapping[str, np.ndarray]]) -> Path:
    """Write spike rasters (step -> population -> (T, n) bool) as :data:`RASTERS_FILE`."""
    buf = io.BytesIO()
    arrays: dict[str, Any] = {f"s{step}_{pop}": np.asarray(spikes, dtype=bool)
                              for step, raster in rasters.items() for pop, spikes in raster.items()}
    np.savez_compressed(buf, **arrays)
    return atomic_write_bytes(path, buf.getvalue())


def read_rasters(path: PathLike) -> dict[int, dict[str, np.ndarray]]:
    """The rasters of :func:`write_rasters` (read without pickles, within
    :data:`RASTER_LIMITS`: every member checked from the archive's directory, then read
    streamed within its limit), in step order. A file that is not one is a ``ValueError``
    (:class:`~snnctl.common.io.CheckpointError` or
    :class:`~snnctl.common.safezip.ZipRefused`) saying why in one line."""
    data = read_user_file(path, MAX_RASTERS_BYTES)
    out: dict[int, dict[str, np.ndarray]] = {}
    try:
        archive = safezip.open_archive(data, RASTER_LIMITS)
        for name in archive.namelist():
            step, _, pop = name[1:-len(".npy")].partition("_")
            blob = safezip.read_member(archive, name, MAX_RASTER_BYTES)
            out.setdefault(int(step), {})[pop] = _npy_bool(blob, name)
    except safezip.ZipRefused as exc:
        raise safezip.ZipRefused(f"{path}: {exc}") from None
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError) as exc:
        raise safezip.ZipRefused(f"{path}: not a readable spike-raster file "
                                 f"({' '.join(str(exc).split())})") from None
    return dict(sorted(out.items()))


def _npy_bool(blob: bytes, name: str) -> np.ndarray:
    """The bool array of the ``.npy`` bytes ``blob``: its header is read first, and its
    shape must account for exactly the bytes that follow (nothing is allocated for a shape
    the data does not hold)."""
    stream = io.BytesIO(blob)
    try:
        version = np.lib.format.read_magic(stream)
        if version not in NPY_VERSIONS:
            raise ValueError(f".npy format version {version}; {NPY_VERSIONS} are read")
        read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                       else np.lib.format.read_array_header_2_0)
        shape, fortran, dtype = read_header(stream)
    except ValueError as exc:
        raise safezip.ZipRefused(f"member {name!r} is not a .npy array ({exc})") from None
    count = math.prod(shape)
    offset = stream.tell()
    if dtype != np.dtype(bool) or count != len(blob) - offset:
        raise safezip.ZipRefused(f"member {name!r} is not a bool raster holding its shape "
                                 f"{shape} ({dtype}, {len(blob) - offset} bytes of data)")
    array = np.frombuffer(blob, dtype=bool, count=count, offset=offset)
    return array.reshape(shape, order="F" if fortran else "C").copy()
