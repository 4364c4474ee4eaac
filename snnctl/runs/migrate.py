"""``snnctl-migrate-checkpoint OLD NEW``: convert a format-1 checkpoint into format 2, once.

Format 1 (snnctl before checkpoints became plain data) is a pickle of Python objects: the
``RunSpec``, the env's ``PlateBatch`` with its NumPy generators, NumPy arrays. Unpickling
builds objects by calling what the file names, so snnctl no longer loads it anywhere else.
This command is the one place in snnctl that unpickles, and only when asked to, by name:
**use it only on a checkpoint you, or someone you trust, wrote with an older snnctl.**

As a second line of defence it unpickles with torch's restricted unpickler
(``weights_only=True``) widened by exactly the classes and functions a format-1 checkpoint of
snnctl's built-in controllers names (:func:`legacy_globals`: snnctl's config dataclasses,
``PlateBatch`` and its state tuples, NumPy arrays, dtypes and generators); a file naming
anything else is refused before anything is unpickled. It writes the same run state as
format 2 (:class:`snnctl.runs.checkpoint.Checkpoint`, plain data), which every other path loads
without running code, and checks that the new file loads.

    snnctl-migrate-checkpoint runs/2026-12-14/RUN/checkpoint.pt runs/2026-12-14/RUN/checkpoint_v2.pt
    mv runs/2026-12-14/RUN/checkpoint_v2.pt runs/2026-12-14/RUN/checkpoint.pt
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

import numpy._core.multiarray as np_multiarray
import numpy.random._pickle as np_pickle
import numpy.random.bit_generator as np_bitgen
from snnctl.baselines.classical import LQRConfig, PDConfig
from snnctl.baselines.ppo_config import PPOConfig
from snnctl.physics.batch import PlateBatch
from snnctl.physics.state_io import BIT_GENERATORS
from snnctl.hardware.config import SerialConfig
from snnctl.metrics import MetricsParams
from snnctl.physics.decision import DecisionParams
from snnctl.physics.observer import ObserverState
from snnctl.physics.params import PlantParams
from snnctl.physics.plant import NoiseStreams, PlantState
from snnctl.snn.config import BDMSNNConfig
from snnctl.spec import RunSpec
from snnctl.physics.state_io import plate_batch_to_data
import torch

from snnctl.runs.checkpoint import (
    CHECKPOINT_VERSION,
    LEGACY_CHECKPOINT_GLOBAL,
    Checkpoint,
    checkpoint_path,
    is_checkpoint_data,
    read_checkpoint,
    save_checkpoint,
)
from snnctl.common.io import CheckpointError, PickledObjectsError, read_user_file, safe_torch_load

LEGACY_VERSION = 1
"""The format version this command converts."""
WARNING = ("snnctl-migrate-checkpoint: WARNING: a format-1 checkpoint is a pickle, and this "
           "unpickles it (restricted to the objects a format-1 checkpoint holds). Use it only on "
           "a checkpoint from a source you trust.")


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


def legacy_globals() -> list[tuple[Callable[..., Any], str]]:
    """The (object, pickled name) pairs a format-1 checkpoint of snnctl's built-in
    controllers names, beyond what ``torch.load(weights_only=True)`` allows anyway."""
    snnctl_classes = [RunSpec, PlantParams, DecisionParams, MetricsParams, BDMSNNConfig,
                      PDConfig, LQRConfig, PPOConfig, SerialConfig, PlateBatch, NoiseStreams,
                      PlantState, ObserverState]
    out: list[tuple[Callable[..., Any], str]] = [
        (c, f"{module}.{c.__qualname__}") for c in snnctl_classes
        for module in LEGACY_MODULES[c.__qualname__]]
    numpy_classes = [np.ndarray, np.dtype, np_bitgen.SeedSequence, *BIT_GENERATORS.values()]
    out += [(c, f"{c.__module__}.{c.__qualname__}") for c in numpy_classes]
    out.append((np.dtype, "numpy.dtype"))
    # The unpickler restores a dtype's state only if its class (numpy.dtypes.*DType) is allowed.
    out += [(getattr(np.dtypes, n), f"numpy.dtypes.{n}") for n in dir(np.dtypes)
            if n.endswith("DType")]
    for name in ("_reconstruct", "scalar"):
        obj = getattr(np_multiarray, name)
        out += [(obj, f"numpy._core.multiarray.{name}"), (obj, f"numpy.core.multiarray.{name}")]
    out += [(getattr(np_pickle, name), f"numpy.random._pickle.{name}")
            for name in ("__generator_ctor", "__bit_generator_ctor")]
    out.append((getattr(np_bitgen, "__pyx_unpickle_SeedSequence"),
                "numpy.random.bit_generator.__pyx_unpickle_SeedSequence"))
    return out


def migrate_checkpoint(old: str | Path, new: str | Path) -> Path:
    """Convert the format-1 checkpoint ``old`` (a run folder or file) into a format-2 file
    ``new`` (a new path); returns it. UNPICKLES ``old``: trusted files only.

    Raises ``ValueError`` (:class:`~snnctl.common.io.CheckpointError`) if ``old`` is not a readable
    format-1 snnctl checkpoint or ``new`` exists.
    """
    src = checkpoint_path(old)
    dst = Path(new)
    if dst.exists():
        raise ValueError(f"{dst} exists; give a new file name (the converted checkpoint is "
                         f"never written over another file)")
    raw = read_user_file(src)
    try:  # the archive checks of every load first; a plain file is not format 1
        data = safe_torch_load(raw, src)
    except PickledObjectsError as exc:
        names = exc.names
    else:
        already = " (it is already plain data)" if is_checkpoint_data(data) else ""
        raise CheckpointError(src, f"not a format-{LEGACY_VERSION} snnctl checkpoint{already}")
    if LEGACY_CHECKPOINT_GLOBAL not in names:
        raise CheckpointError(src, f"not a format-{LEGACY_VERSION} snnctl checkpoint (it names "
                                   f"no {LEGACY_CHECKPOINT_GLOBAL}); nothing was unpickled")
    allowed = legacy_globals()
    foreign = sorted(set(names) - {name for _, name in allowed})
    if foreign:
        raise CheckpointError(src, f"it names {foreign}, which a format-{LEGACY_VERSION} "
                                   f"snnctl checkpoint does not hold; refused, nothing was "
                                   f"unpickled")
    try:
        with torch.serialization.safe_globals(list(allowed)):
            state = torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - whatever the pickle raised
        raise CheckpointError(src, f"could not be unpickled ({type(exc).__name__}: "
                                   f"{str(exc)[:300]})") from None
    if not isinstance(state, dict) or state.get("version") != LEGACY_VERSION \
            or "spec" not in state:
        raise CheckpointError(src, f"not a format-{LEGACY_VERSION} snnctl checkpoint")
    try:
        checkpoint = _converted(state)
    except (AttributeError, KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(src, f"its format-{LEGACY_VERSION} content cannot be converted "
                                   f"({type(exc).__name__}: {exc})") from None
    save_checkpoint(dst, checkpoint)
    read_checkpoint(dst)  # the new file loads the safe way
    return dst


def _converted(state: dict) -> Checkpoint:
    """The :class:`Checkpoint` of an unpickled format-1 state dict."""
    env = state.get("env")
    env_data = None
    if env is not None:
        env_data = {"batch": plate_batch_to_data(env["batch"]),
                    "needs_reset": bool(env.get("needs_reset", False))}
    return Checkpoint(
        spec=_rebuilt(state["spec"]), step=int(state["step"]), episode=int(state["episode"]),
        completed=bool(state["completed"]), controller_name=str(state["controller_name"]),
        controller=state["controller"], env=env_data, obs=np.asarray(state["obs"]),
        trajectory={k: np.asarray(v) for k, v in state["trajectory"].items()},
        config_text=str(state.get("config_text", "")))


def _rebuilt(obj: Any) -> Any:
    """An unpickled dataclass rebuilt through its class (fields added since it was pickled
    take their defaults; ``__post_init__`` checks the values)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        values = vars(obj)
        return type(obj)(**{f.name: _rebuilt(values[f.name]) for f in dataclasses.fields(obj)
                            if f.init and f.name in values})
    return obj
