"""``snnctl-migrate-checkpoint OLD NEW``: convert a format-1 checkpoint into plain data, once.

Format 1 (snnctl before checkpoints became plain data) is a ``torch.save`` pickle of Python
objects: the ``RunSpec`` and its config dataclasses, the env's ``PlateBatch`` with its NumPy
generators, NumPy arrays, torch tensors. Unpickling it the usual way builds those objects by
calling what the file names and copying the file's values into them, so snnctl loads it
nowhere, and this command never unpickles it that way either.

**What it trusts, and what it does not.** It trusts nothing in the file. It reads it as
follows (:mod:`snnctl.runs.legacy_pickle`):

1. At most :data:`~snnctl.runs.legacy_pickle.MAX_INPUT_BYTES` are read; the file must be an
   intact ``torch.save`` archive (zip, stored members, CRC-32s, one ``data.pkl``).
2. Its pickle's opcodes are walked without building anything: it must be protocol 2, use
   only the opcodes ``torch.save`` writes and name only the globals a format-1 checkpoint of
   snnctl's built-in controllers names (:func:`legacy_globals` and
   :data:`~snnctl.runs.legacy_pickle.DATA_GLOBALS`); otherwise it is refused before
   unpickling, naming what it found.
3. It is unpickled with every one of those globals replaced by an inert stand-in that only
   records the arguments, state and items the pickle gives it. No snnctl, NumPy or torch
   class or function is called, and nothing from the file reaches a real object's
   ``__dict__`` or ``__setstate__``.
4. The records become values: plain data; arrays, scalars and tensors only from buffers whose
   dtype (numbers and bools), shape and length are checked before anything is allocated;
   generator states as plain dicts. Then every real object is built by its own validated
   constructor: the dataclasses through :func:`snnctl.common.plaindata.from_plain` (unknown
   fields and wrongly typed values refused, ``__post_init__`` checks, fields added since
   format 1 take their defaults), the env's state through
   :func:`snnctl.physics.state_io.plate_batch_from_data` (a fresh ``PlateBatch`` of the
   spec's plant, every array of its shape and dtype, every generator state checked), the
   :class:`~snnctl.runs.checkpoint.Checkpoint` through its own checks.
5. The result is written atomically as plain data, and read back the way every other path
   reads a checkpoint; a file that does not read back is removed.

Anything that does not fit is a :class:`~snnctl.common.io.CheckpointError` (a ``ValueError``)
whose one-line message names the file and what is wrong; the command exits 2 and writes
nothing.

Where the promise ends: the converted checkpoint holds the *values* the old file held, within
the types and checks above: the spec's paths, ports, sizes and seeds, the controller's
weights and state (checked by the controller when a run resumes from it, as for any
checkpoint). A hostile file can make a valid checkpoint of its choosing, so resume a
converted checkpoint only if you trust where the old file came from. The reading itself
relies on CPython's unpickler, :mod:`zipfile` and NumPy being memory-safe on the inputs
that reach them (bounded, checked buffers only).

    snnctl-migrate-checkpoint runs/2026-12-14/RUN/checkpoint.pt runs/2026-12-14/RUN/checkpoint_v2.pt
    mv runs/2026-12-14/RUN/checkpoint_v2.pt runs/2026-12-14/RUN/checkpoint.pt
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch

from snnctl.baselines.classical import LQRConfig, PDConfig
from snnctl.baselines.ppo_config import PPOConfig
from snnctl.common import plaindata
from snnctl.common.io import CheckpointError, one_line, read_user_file
from snnctl.hardware.config import SerialConfig
from snnctl.metrics import MetricsParams
from snnctl.physics.batch import PlateBatch
from snnctl.physics.decision import DecisionParams
from snnctl.physics.observer import ObserverState
from snnctl.physics.params import PlantParams
from snnctl.physics.plant import NoiseStreams, PlantState
from snnctl.physics.state_io import ARRAYS, plate_batch_from_data, plate_batch_to_data
from snnctl.runs.checkpoint import (
    CHECKPOINT_FORMAT,
    LEGACY_CHECKPOINT_GLOBAL,
    Checkpoint,
    checkpoint_path,
    read_checkpoint,
    save_checkpoint,
)
from snnctl.runs.legacy_pickle import (
    DATA_GLOBALS,
    MAX_INPUT_BYTES,
    TENSOR_GLOBALS,
    LegacyArchive,
    LegacyDataError,
    LegacyReader,
    Record,
    RecordingUnpickler,
    describe,
    read_archive,
    scan_pickle,
    stand_ins,
)
from snnctl.snn.config import BDMSNNConfig
from snnctl.spec import RunSpec

LEGACY_VERSION = 1
"""The format version this command converts."""
WARNING = ("snnctl-migrate-checkpoint: WARNING: the converted checkpoint holds the values the "
           "old file held (the spec's paths, ports and sizes, the controller's weights); "
           "nothing in the file was run, but resume it only if you trust where it came from.")
"""Printed (stderr) after a conversion."""

LEGACY_MODULES = {
    "RunSpec": ("snnctl.spec", "snnctl.runner"),
    "PlantParams": ("snnctl.envs.params",),
    "DecisionParams": ("snnctl.envs.decision",),
    "MetricsParams": ("snnctl.evaluation.metrics",),
    "BDMSNNConfig": ("snnctl.snn.config",),
    "PDConfig": ("baselines.classical",),
    "LQRConfig": ("baselines.classical",),
    "PPOConfig": ("baselines.ppo_config", "baselines.ppo"),
    "SerialConfig": ("snnctl.hardware.config",),
    "PlateBatch": ("snnctl.envs.ball_on_plate",),
    "NoiseStreams": ("snnctl.envs.physics",),
    "PlantState": ("snnctl.envs.physics",),
    "ObserverState": ("snnctl.envs.observer",),
}
"""Where format-1 checkpoints name snnctl's classes (the modules they lived in while snnctl
wrote format 1; several have moved since): class name -> its pickled module(s)."""

FORMAT_1_KEYS = ("version", "spec", "step", "episode", "completed", "controller_name",
                 "controller", "env", "obs", "trajectory", "config_text")
"""The entries of a format-1 checkpoint's dict."""
FORMAT_1_OPTIONAL = ("env", "config_text")
"""Entries a format-1 checkpoint may lack (no env state; no config text)."""
ENV_KEYS = ("batch", "needs_reset")
"""Entries of a format-1 env state (the env's ``PlateBatch`` and its reset flag)."""
PLATE_BATCH_FIELDS = ("batch", "state", "obs_state", *ARRAYS, "noise")
"""The pickled ``PlateBatch`` attributes the env state is made of."""
PLATE_BATCH_DERIVED = ("params", "decision", "target")
"""``PlateBatch`` attributes that follow from the spec (not read: the batch is rebuilt from
the spec's plant and task)."""
NOISE_FIELDS = ("block", "generators", "_meas", "_kick", "_index")
"""The pickled ``NoiseStreams`` attributes the env state is made of."""
NOISE_DERIVED = ("params", "_rows")
"""``NoiseStreams`` attributes that follow from the spec and batch size (not read)."""


def legacy_globals() -> list[tuple[type, str]]:
    """The snnctl classes a format-1 checkpoint names, each with the name it pickled it
    under (:data:`LEGACY_MODULES`): what the names meant. The migration never calls or fills
    these classes with the file's values; it builds them from checked plain values through
    their constructors."""
    snnctl_classes: list[type] = [RunSpec, PlantParams, DecisionParams, MetricsParams,
                                  BDMSNNConfig, PDConfig, LQRConfig, PPOConfig, SerialConfig,
                                  PlateBatch, NoiseStreams, PlantState, ObserverState]
    return [(c, f"{module}.{c.__qualname__}") for c in snnctl_classes
            for module in LEGACY_MODULES[c.__qualname__]]


def allowed_globals() -> tuple[str, ...]:
    """Every global a format-1 checkpoint may name: snnctl's (:func:`legacy_globals`) and
    NumPy's, torch's and the standard library's (``legacy_pickle.DATA_GLOBALS``)."""
    return (*(name for _, name in legacy_globals()), *DATA_GLOBALS)


def dataclass_tags() -> dict[str, str]:
    """Pickled name -> plain-data name of each snnctl dataclass a format-1 checkpoint holds."""
    out = {}
    for cls, name in legacy_globals():
        tag = plaindata.registered_name(cls) if dataclasses.is_dataclass(cls) else None
        if tag is not None:
            out[name] = tag
    return out


def _pickled_names(cls: type) -> tuple[str, ...]:
    return tuple(f"{module}.{cls.__qualname__}" for module in LEGACY_MODULES[cls.__qualname__])


# ----------------------------------------------------------------------------------------
def migrate_checkpoint(old: str | Path, new: str | Path) -> Path:
    """Convert the format-1 checkpoint ``old`` (a run folder or file) into a plain-data file
    ``new`` (a new path); returns it. Nothing in ``old`` is run or trusted (module
    docstring); the result holds its values, so resume it only if you trust its source.

    Raises ``ValueError`` (a :class:`~snnctl.common.io.CheckpointError` naming the file) if
    ``new`` exists, if ``old`` is not a readable format-1 snnctl checkpoint, or if ``new``
    cannot be written; then ``new`` does not exist.
    """
    src = checkpoint_path(old)
    dst = Path(new)
    if dst.exists():
        raise ValueError(f"{dst} exists; give a new file name (the converted checkpoint is "
                         f"never written over another file)")
    archive = read_archive(read_user_file(src, max_bytes=MAX_INPUT_BYTES), src)
    scan = scan_pickle(archive.pickle)
    if LEGACY_CHECKPOINT_GLOBAL not in scan.names:
        raise CheckpointError(src, _not_format_1(archive, scan.names, scan.problem))
    foreign = sorted(set(scan.names) - set(allowed_globals()))
    if foreign:
        raise CheckpointError(src, f"it names {foreign[:8]}, which a format-{LEGACY_VERSION} "
                                   f"snnctl checkpoint does not hold; refused, nothing was "
                                   f"unpickled")
    if scan.problem is not None:
        raise CheckpointError(src, f"{scan.problem}; refused, nothing was unpickled")
    kinds = stand_ins(allowed_globals())
    state = _unpickled(archive.pickle, kinds, src)
    reader = LegacyReader(archive, kinds, dataclass_tags())
    try:
        checkpoint = _converted(state, reader)
    except (ValueError, RecursionError, MemoryError) as exc:  # (PlainDataError, LegacyDataError)
        raise CheckpointError(src, f"its format-{LEGACY_VERSION} content cannot be converted "
                                   f"({one_line(exc)[:400] or type(exc).__name__})") from None
    _write_checked(dst, checkpoint)
    return dst


def _not_format_1(archive: LegacyArchive, names: tuple[str, ...], problem: str | None) -> str:
    """Why a file that names no pickled ``RunSpec`` is refused (a file of plain data and
    tensors, such as a format-2 checkpoint, is read, inertly, to say whether it is one)."""
    if problem is None and all(n in TENSOR_GLOBALS or n.startswith("torch.") for n in names):
        try:
            data = RecordingUnpickler(archive.pickle, stand_ins(names)).load()
        except Exception:  # noqa: BLE001 - a damaged pickle: just not format 1
            data = None
        if isinstance(data, dict) and data.get("format") == CHECKPOINT_FORMAT:
            return f"not a format-{LEGACY_VERSION} snnctl checkpoint (it is already plain data)"
        return f"not a format-{LEGACY_VERSION} snnctl checkpoint"
    return (f"not a format-{LEGACY_VERSION} snnctl checkpoint (it names no "
            f"{LEGACY_CHECKPOINT_GLOBAL}); nothing was unpickled")


def _unpickled(data: bytes, kinds: dict[str, type[Record]], src: Path) -> Any:
    """The pickle ``data`` unpickled into inert records (:class:`RecordingUnpickler`)."""
    try:
        return RecordingUnpickler(data, kinds).load()
    except Exception as exc:  # noqa: BLE001 - whatever the crafted pickle raised
        raise CheckpointError(src, f"its pickle could not be read ({type(exc).__name__}: "
                                   f"{one_line(exc)[:300]})") from None


def _write_checked(dst: Path, checkpoint: Checkpoint) -> None:
    """Write ``checkpoint`` to ``dst`` (atomically) and read it back the safe way; on any
    failure ``dst`` is left absent."""
    try:
        save_checkpoint(dst, checkpoint)
    except OSError as exc:
        raise CheckpointError(dst, f"cannot be written ({exc.strerror or exc})") from None
    try:
        read_checkpoint(dst)
    except CheckpointError as exc:
        dst.unlink(missing_ok=True)
        raise CheckpointError(dst, f"the converted checkpoint does not read back "
                                   f"({exc.problem}); removed") from None


# ----------------------------------------------------------------------------------------
# records -> the checkpoint
def _converted(state: Any, reader: LegacyReader) -> Checkpoint:
    """The :class:`Checkpoint` of an unpickled format-1 state dict (records), built through
    the dataclasses' own constructors from checked plain values."""
    if not isinstance(state, dict) or not all(isinstance(k, str) for k in state):
        raise LegacyDataError(f"not a format-{LEGACY_VERSION} snnctl checkpoint (its pickle "
                              f"holds no dict of named entries)")
    version = state.get("version")
    if type(version) is not int or version != LEGACY_VERSION:
        raise LegacyDataError(f"version: {describe(version)}, expected {LEGACY_VERSION}")
    missing = [k for k in FORMAT_1_KEYS if k not in state and k not in FORMAT_1_OPTIONAL]
    unknown = sorted(set(state) - set(FORMAT_1_KEYS))
    if missing or unknown:
        raise LegacyDataError(f"the entries {sorted(state)[:12]} are not those of a "
                              f"format-{LEGACY_VERSION} checkpoint (missing {missing}, unknown "
                              f"{unknown[:5]})")
    spec = reader.plain(state["spec"], "spec")
    if not (isinstance(spec, dict) and spec.get(plaindata.TAG) == plaindata.registered_name(
            RunSpec)):
        raise LegacyDataError(f"spec: {type(spec).__name__}, expected a pickled RunSpec")
    body = {name: reader.plain(state[name], name)
            for name in FORMAT_1_KEYS if name in state and name not in ("version", "env")}
    body.update(spec=spec, env=None)  # (the env's state is rebuilt once the spec is)
    checkpoint = plaindata.from_plain(body, Checkpoint, "")
    env = state.get("env")
    if env is None:
        return checkpoint
    return dataclasses.replace(checkpoint, env=_env_data(env, reader, checkpoint.spec))


def _env_data(env: Any, reader: LegacyReader, spec: RunSpec) -> dict[str, Any]:
    """The env state (``BallOnPlateEnv.get_state``) of a format-1 ``{"batch": PlateBatch,
    "needs_reset": bool}``: the batch rebuilt as a fresh ``PlateBatch`` of the spec's plant
    and task (:func:`plate_batch_from_data`, which checks every array and generator)."""
    if not isinstance(env, dict) or "batch" not in env or not set(env) <= set(ENV_KEYS):
        raise LegacyDataError(f"env: expected a dict of {list(ENV_KEYS)}")
    needs_reset = reader.plain(env.get("needs_reset", False), "env.needs_reset")
    if not isinstance(needs_reset, bool):
        raise LegacyDataError("env.needs_reset: expected a bool")
    if not isinstance(spec.plant, PlantParams) or not isinstance(spec.task, DecisionParams):
        raise LegacyDataError(f"env: a plate's state in a run of {type(spec.plant).__name__}")
    data = _plate_batch(env["batch"], reader)
    try:
        batch = plate_batch_from_data(data, spec.plant, spec.task)
    except ValueError as exc:
        raise LegacyDataError(f"env.batch: {exc}") from None
    return {"batch": plate_batch_to_data(batch), "needs_reset": needs_reset}


def _plate_batch(node: Any, reader: LegacyReader) -> dict[str, Any]:
    """The :func:`plate_batch_to_data` dict of a pickled ``PlateBatch`` (records), unchecked
    against the plant (that is :func:`plate_batch_from_data`'s)."""
    where = "env.batch"
    fields = reader.fields(node, _pickled_names(PlateBatch), where)
    _expect_attributes(fields, PLATE_BATCH_FIELDS, PLATE_BATCH_DERIVED, where)
    noise = reader.fields(fields["noise"], _pickled_names(NoiseStreams), f"{where}.noise")
    _expect_attributes(noise, NOISE_FIELDS, NOISE_DERIVED, f"{where}.noise")
    generators = noise["generators"]
    if not isinstance(generators, list):
        raise LegacyDataError(f"{where}.noise.generators: expected a list of generators")
    return {
        "batch": reader.plain(fields["batch"], f"{where}.batch"),
        "state": _named_tuple(fields["state"], PlantState, reader, f"{where}.state"),
        "obs_state": _named_tuple(fields["obs_state"], ObserverState, reader,
                                  f"{where}.obs_state"),
        **{name: _tensor(fields[name], reader, f"{where}.{name}") for name in ARRAYS},
        "noise": {"block": reader.plain(noise["block"], f"{where}.noise.block"),
                  "generators": [reader.generator_state(g, f"{where}.noise.generators[{i}]")
                                 for i, g in enumerate(generators)],
                  "meas": _tensor(noise["_meas"], reader, f"{where}.noise._meas"),
                  "kick": _tensor(noise["_kick"], reader, f"{where}.noise._kick"),
                  "index": _tensor(noise["_index"], reader, f"{where}.noise._index")},
    }


def _expect_attributes(fields: dict[str, Any], needed: tuple[str, ...],
                       derived: tuple[str, ...], where: str) -> None:
    """LegacyDataError unless ``fields`` has every ``needed`` attribute and no others than
    the ``derived`` ones."""
    missing = [k for k in needed if k not in fields]
    unknown = sorted(set(fields) - set(needed) - set(derived))
    if missing or unknown:
        raise LegacyDataError(f"{where}: attributes missing {missing[:5]} or unknown "
                              f"{unknown[:5]}")


def _named_tuple(node: Any, cls: type[PlantState] | type[ObserverState], reader: LegacyReader,
                 where: str) -> dict[str, torch.Tensor]:
    """The arrays of a pickled NamedTuple of arrays (``PlantState``, ``ObserverState``) by
    field name, as tensors."""
    names: tuple[str, ...] = cls._fields
    rec = reader.record(node, _pickled_names(cls), where)
    if rec.built or rec.items or len(rec.args) != len(names):
        raise LegacyDataError(f"{where}: expected a {cls.__qualname__} of {len(names)} arrays "
                              f"{list(names)}")
    return {name: _tensor(value, reader, f"{where}.{name}")
            for name, value in zip(names, rec.args)}


def _tensor(node: Any, reader: LegacyReader, where: str) -> torch.Tensor:
    """A pickled NumPy array as a (fresh) tensor."""
    return torch.from_numpy(reader.array(node, where))
