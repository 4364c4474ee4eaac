"""Run checkpoints (``checkpoint.pt``): plain data, read without running code from the file.

A checkpoint holds the run's :class:`~snnctl.spec.RunSpec`, the controller's and the env's
state, the observation the next step acts on and the trajectory so far, so that an
interrupted run resumes bit for bit (:func:`snnctl.runs.session.resume`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from snnctl.common import plaindata
from snnctl.common.io import (
    MAX_USER_FILE_BYTES,
    CheckpointError,
    PickledObjectsError,
    TorchArchiveLimits,
    atomic_torch_save,
    read_user_file,
    safe_torch_load,
)
from snnctl.spec import RunSpec

CHECKPOINT_FILE = "checkpoint.pt"
"""Name of the run's checkpoint in its folder."""
CHECKPOINT_FORMAT = "snnctl-checkpoint"
"""The ``"format"`` entry that marks a file as an snnctl run checkpoint."""
CHECKPOINT_VERSION = 3
"""Format version of ``checkpoint.pt``: 3 = plain data naming the run's plant kind. Version 2
(plain data without it) is read as version 3 (:func:`upgrade_v2`); version 1 pickled Python
objects and is read only by ``snnctl-migrate-checkpoint`` (:mod:`snnctl.runs.migrate`)."""
MAX_CHECKPOINT_BYTES = MAX_USER_FILE_BYTES
"""Largest ``checkpoint.pt`` read (2 GiB), and largest tensor section (the flat buffer of one
dtype) in it: a checkpoint grows by about 0.2 kB per recorded step (the trajectory), so this
is some ten million steps; a file past it is refused before it is read."""
MAX_CHECKPOINT_JSON_BYTES = 64 << 20
"""Largest pickle section (``data.pkl``: the JSON text of the spec, the controller's and env's
plain state, tensors replaced by references; some 20 kB in snnctl's checkpoints), 64 MiB."""
CHECKPOINT_LIMITS = TorchArchiveLimits(max_pickle_bytes=MAX_CHECKPOINT_JSON_BYTES,
                                       max_tensor_bytes=MAX_CHECKPOINT_BYTES,
                                       max_total_bytes=MAX_CHECKPOINT_BYTES)
"""The sections' limits, checked from the archive's directory before ``torch.load`` (an
unknown or oversized section is refused by name)."""
UPGRADABLE_VERSIONS = (2,)
"""Earlier plain-data versions read (and upgraded in memory) as this one."""
CHECKPOINT_KEYS = ("format", "version", *plaindata.STORED_KEYS)
"""Entries of a format-2 file: the marks, the :class:`Checkpoint` fields as JSON text (tensors
replaced by references) and the tensor buffers they refer to."""
LEGACY_CHECKPOINT_GLOBAL = "snnctl.runner.RunSpec"
"""A pickled global every format-1 checkpoint names (its pickled :class:`RunSpec`)."""
LEGACY_CHECKPOINT_MODULES = ("snnctl.", "baselines.", "numpy.")
"""Where every global a format-1 checkpoint of snnctl names comes from."""

CONFIG_DATACLASSES = {
    "RunSpec": ("snnctl.spec", "RunSpec"),
    "TrainingSpec": ("snnctl.spec", "TrainingSpec"),
    "PlantParams": ("snnctl.physics.params", "PlantParams"),
    "DecisionParams": ("snnctl.physics.decision", "DecisionParams"),
    "CartPoleParams": ("snnctl.tasks.cartpole", "CartPoleParams"),
    "CartPoleEnvParams": ("snnctl.envs.cartpole", "CartPoleEnvParams"),
    "MetricsParams": ("snnctl.metrics", "MetricsParams"),
    "BDMSNNConfig": ("snnctl.snn.config", "BDMSNNConfig"),
    "PDConfig": ("snnctl.baselines.classical", "PDConfig"),
    "LQRConfig": ("snnctl.baselines.classical", "LQRConfig"),
    "PPOConfig": ("snnctl.baselines.ppo_config", "PPOConfig"),
    "SerialConfig": ("snnctl.hardware.config", "SerialConfig"),
}
"""The config dataclasses a checkpoint may hold, by their plain-data name (modules are
imported when a checkpoint holds one; a controller registered with a ``config_type`` adds
its own)."""
for _name, (_module, _attribute) in CONFIG_DATACLASSES.items():
    plaindata.register_lazy_dataclass(_name, _module, _attribute)


@dataclass(frozen=True)
class Checkpoint:
    """What ``checkpoint.pt`` holds (format :data:`CHECKPOINT_VERSION`), as typed objects.

    On disk it is plain data (:mod:`snnctl.common.plaindata`), written by ``torch.save`` and read
    by ``torch.load(weights_only=True)``: ``{"format": CHECKPOINT_FORMAT, "version":
    CHECKPOINT_VERSION, "json": <these fields as JSON text>, "tensors": <one flat tensor per
    dtype>}``. In the JSON the spec and its configs are dicts, every tensor or array a
    reference into the buffers (:func:`snnctl.common.plaindata.pack_tensors`), the env's generators
    their ``bit_generator.state``.
    """

    spec: RunSpec
    step: int
    """Control steps done (rows of ``trajectory``)."""
    episode: int
    """The episode the next step belongs to."""
    completed: bool
    """All ``spec.steps`` steps are done."""
    controller_name: str
    controller: dict[str, Any]
    """The controller's ``state_dict()``; numpy arrays in it are read back as tensors."""
    env: dict[str, Any] | None
    """The env's ``get_state()`` (:mod:`snnctl.physics.state_io`); None for a real plate."""
    obs: np.ndarray
    """The observation the next step acts on (the plate's: ``(4,)``)."""
    trajectory: dict[str, np.ndarray]
    """The trajectory columns so far, ``step`` rows each."""
    config_text: str = ""
    wall_s: float = 0.0
    """Wall time of the run's steps so far, over all its segments (a resumed run adds its
    own), s."""
    trained: dict[str, Any] = dataclasses.field(default_factory=dict)
    """What the controller was trained with before the run's first step
    (``train_env_steps``, ``train_wall_s``: :func:`snnctl.runs.session.trained_before`);
    empty in a checkpoint from before it was kept (read as not known)."""

    def __post_init__(self) -> None:
        if not 0 <= self.step <= self.spec.steps:
            raise ValueError(f"step={self.step} must lie in [0, spec.steps={self.spec.steps}]")
        if self.episode < 0:
            raise ValueError(f"episode={self.episode} must be >= 0")
        episodes_done = 0 < self.spec.episodes <= self.episode
        if self.completed and self.step != self.spec.steps and not episodes_done:
            raise ValueError(f"completed=True at step {self.step} of {self.spec.steps} "
                             f"(episode {self.episode} of {self.spec.episodes})")
        if self.controller_name != self.spec.controller:
            raise ValueError(f"controller_name={self.controller_name!r} is not the spec's "
                             f"controller {self.spec.controller!r}")
        if np.ndim(self.obs) != 1:
            raise ValueError(f"obs has shape {np.shape(self.obs)}; expected one observation "
                             f"(N,)")
        bad = {k: np.shape(v) for k, v in self.trajectory.items()
               if np.shape(v) != (self.step,)}
        if bad:
            raise ValueError(f"trajectory columns {bad} do not have {self.step} rows")


def checkpoint_path(path: str | Path) -> Path:
    """The ``checkpoint.pt`` of a run folder, or ``path`` itself when it is not a folder."""
    p = Path(path)
    return p / CHECKPOINT_FILE if p.is_dir() else p


def save_checkpoint(path: str | Path, checkpoint: Checkpoint) -> Path:
    """Write ``checkpoint`` to ``path`` atomically, as plain data."""
    tree = plaindata.fields_to_plain(checkpoint, "checkpoint")
    return atomic_torch_save(path, {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
                                    **plaindata.to_stored(tree)})


def read_checkpoint(path: str | Path) -> Checkpoint:
    """The :class:`Checkpoint` of a run folder or a ``checkpoint.pt``, read without running
    any code from the file.

    Anything wrong — missing, empty, truncated, damaged, another program's file, pickled
    objects, another format version, entries that are not what they should be — is a
    :class:`~snnctl.common.io.CheckpointError` (a ``ValueError``) whose message is one line:
    ``checkpoint PATH: <what is wrong>``.
    """
    given = Path(path)
    if given.is_dir() and not (given / CHECKPOINT_FILE).exists():
        raise CheckpointError(given, f"no {CHECKPOINT_FILE} in this folder (not a run folder, "
                                     f"or its run never reached a checkpoint)")
    p = checkpoint_path(path)
    if not p.exists():
        raise CheckpointError(p, "no such file or folder")
    return decode_checkpoint(checkpoint_data(p), p)


def checkpoint_data(path: Path) -> Any:
    """The plain data of the ``torch.save`` file ``path`` (:func:`snnctl.common.io.safe_torch_load`);
    a format-1 snnctl checkpoint is refused with the way to convert it."""
    try:
        return safe_torch_load(read_user_file(path, MAX_CHECKPOINT_BYTES), path,
                               limits=CHECKPOINT_LIMITS)
    except PickledObjectsError as exc:
        if LEGACY_CHECKPOINT_GLOBAL not in exc.names:
            raise
        foreign = [n for n in exc.names if not n.startswith(LEGACY_CHECKPOINT_MODULES)]
        if foreign:
            raise CheckpointError(path, f"refused: a format-1 checkpoint that also holds "
                                        f"pickled {foreign[:4]}, which no snnctl checkpoint "
                                        f"holds (not even snnctl-migrate-checkpoint converts "
                                        f"it)") from None
        raise CheckpointError(path, f"format version 1 (pickled Python objects), which snnctl "
                                    f"no longer loads because loading it runs code named in "
                                    f"the file; if you trust where it came from, convert it "
                                    f"once with: snnctl-migrate-checkpoint {path} NEW") from None


def is_checkpoint_data(data: Any) -> bool:
    """True if ``data`` (plain data of a file) claims to be an snnctl run checkpoint."""
    return isinstance(data, dict) and data.get("format") == CHECKPOINT_FORMAT


def decode_checkpoint(data: Any, p: Path) -> Checkpoint:
    """The :class:`Checkpoint` that plain ``data`` (read from file ``p``) holds, or
    :class:`~snnctl.common.io.CheckpointError` saying what is wrong."""
    if not is_checkpoint_data(data):
        raise CheckpointError(p, f"not an snnctl checkpoint (it holds {_describe(data)}; an "
                                 f"snnctl checkpoint is a dict with format="
                                 f"{CHECKPOINT_FORMAT!r})")
    version = data.get("version")
    if version != CHECKPOINT_VERSION and version not in UPGRADABLE_VERSIONS:
        if isinstance(version, int) and not isinstance(version, bool) \
                and version > CHECKPOINT_VERSION:
            problem = (f"format version {version} is newer than this snnctl reads "
                       f"({CHECKPOINT_VERSION}); update snnctl")
        elif isinstance(version, int) and not isinstance(version, bool) and version >= 1:
            problem = (f"format version {version}; this snnctl reads version "
                       f"{CHECKPOINT_VERSION} (convert it with snnctl-migrate-checkpoint)")
        else:
            problem = f"format version {version!r} is unknown (expected {CHECKPOINT_VERSION})"
        raise CheckpointError(p, problem)
    if set(data) != set(CHECKPOINT_KEYS):
        raise CheckpointError(p, f"malformed: entries {sorted(map(str, data))}, expected "
                                 f"{list(CHECKPOINT_KEYS)}")
    try:
        body = plaindata.from_stored({k: data[k] for k in plaindata.STORED_KEYS})
        if version == 2:
            body = upgrade_v2(body)
        return plaindata.from_plain(body, Checkpoint, "")
    except plaindata.PlainDataError as exc:
        raise CheckpointError(p, f"malformed: {exc}") from None
    except RecursionError:
        raise CheckpointError(p, "malformed: its data is nested too deeply") from None


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """:func:`read_checkpoint` as a dict of the :class:`Checkpoint` fields and ``version``."""
    ck = read_checkpoint(path)
    return {"version": CHECKPOINT_VERSION,
            **{f.name: getattr(ck, f.name) for f in dataclasses.fields(Checkpoint)}}


def _describe(data: Any) -> str:
    """What a foreign checkpoint holds, in a few words."""
    if isinstance(data, dict):
        keys = sorted(map(str, data))
        return f"a dict of {keys[:5]}{' ...' if len(keys) > 5 else ''}"
    return f"a {type(data).__module__}.{type(data).__qualname__}"


def upgrade_v2(body: Any) -> Any:
    """The plain data of a format-2 checkpoint as format 3: its spec names its plant kind
    (``plant_kind``: the beam for a one-axis plate, CartPole for a CartPole task, else the
    plate), and a CartPole run's env id moves from its task config to its plant's. Anything
    else is left for the decoder to check."""
    spec = body.get("spec") if isinstance(body, dict) else None
    if not isinstance(spec, dict) or "plant_kind" in spec:
        return body
    task, plant = spec.get("task"), spec.get("plant")
    if isinstance(task, dict) and task.get(plaindata.TAG) == "CartPoleParams":
        spec["plant_kind"] = "cartpole"
        spec["plant"] = {plaindata.TAG: "CartPoleEnvParams",
                         "env_id": task.pop("env_id", "CartPole-v1")}
        controller = body.get("controller")
        decision = controller.get("decision") if isinstance(controller, dict) else None
        if isinstance(decision, dict):
            decision.pop("env_id", None)
    elif isinstance(plant, dict) and plant.get("axes") == 1:
        spec["plant_kind"] = "beam"
    else:
        spec["plant_kind"] = "plate"
    trajectory = body.get("trajectory")
    if isinstance(trajectory, dict) and isinstance(task, dict):
        upgrade_v2_trajectory(trajectory, spec.get("controller"), task.get("hold_steps", 1))
    return body


V2_AXES = ("_x", "_y", "")
"""Column suffixes of a format-2 trajectory's per-axis columns (and CartPole's, none)."""


def upgrade_v2_trajectory(trajectory: dict[str, Any], controller: Any, hold_steps: Any) -> None:
    """A format-2 trajectory's columns (in place) as format 3 records them, so that a run
    interrupted under the earlier version resumes:

    * ``env_reward<axis>`` is format 2's ``reward<axis>`` (the env's reward of the step), and
      ``reward<axis>`` (the reward the controller's rule received) is NaN: not recorded;
    * ``obs_<axis>_m`` and ``obs_v<axis>_m_s`` (the observation the step acted on) are the
      previous row's measured position and velocity within an episode, NaN at an episode's
      first step (the reset's observation was not recorded);
    * a BDM-SNN's ``decided`` is every ``hold_steps``-th step of an episode, from its first.
    """
    def column(name: str) -> np.ndarray:
        return np.asarray(torch.as_tensor(trajectory[name]).cpu().numpy())

    if "step" not in trajectory or "env_reward" in trajectory or any(
            f"env_reward{a}" in trajectory for a in V2_AXES):
        return
    rows = column("step").shape[0]
    episode = column("episode") if "episode" in trajectory else np.zeros(rows, np.int64)
    first = np.ones(rows, dtype=bool)
    first[1:] = episode[1:] != episode[:-1]
    for a in V2_AXES:
        if f"reward{a}" in trajectory:
            trajectory[f"env_reward{a}"] = trajectory[f"reward{a}"]
            trajectory[f"reward{a}"] = torch.full((rows,), float("nan"), dtype=torch.float64)
    for ax in ("x", "y"):
        for new, old in ((f"obs_{ax}_m", f"{ax}_m"), (f"obs_v{ax}_m_s", f"v{ax}_m_s")):
            if old in trajectory and new not in trajectory:
                prev = np.concatenate([[np.nan], column(old)[:-1].astype(np.float64)])
                trajectory[new] = torch.from_numpy(np.where(first, np.nan, prev))
    if controller == "bdm_snn" and "decided" not in trajectory:
        hold = int(hold_steps) if isinstance(hold_steps, int) and hold_steps >= 1 else 1
        start = np.maximum.accumulate(np.where(first, np.arange(rows), 0))
        trajectory["decided"] = torch.from_numpy((np.arange(rows) - start) % hold == 0)
