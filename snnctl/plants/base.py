"""What a kind of plant owns, and the registry of kinds.

A *plant kind* (``plant.kind`` in the config: ``plate``, ``beam``, ``cartpole``) owns
everything about a run that depends on the plant: the dataclass of its ``plant.*`` config,
the task configs it runs, its env (simulated, or a real plate over the serial line), the
trajectory row of a step, the values the progress display and TensorBoard show, its metrics,
and its figures. The closed loop (:mod:`snnctl.loop`) and the run folders (:mod:`snnctl.runs`)
are the same for every plant; they look the kind up by name (:data:`PLANTS`) and call it.

A new plant is one module defining a :class:`Plant` subclass and registering it, and one
config file ``conf/plant/<name>.yaml`` with ``kind: <name>`` (the documentation's "Adding a
plant" walks through the ball-and-beam, :mod:`snnctl.plants.beam`).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar, NamedTuple

import numpy as np

from snnctl.common.registry import Registry
from snnctl.metrics import MetricsParams, latency_stats_us
from snnctl.spec import RunSpec


class PlotJob(NamedTuple):
    """The figures of one run: ``PLANTS.get(plant).draw(**kwargs)``, in the plot worker or in
    process (:mod:`snnctl.runs.plot_worker`)."""

    plant: str
    """The plant kind whose :meth:`Plant.draw` draws them."""
    kwargs: dict[str, Any]
    """Its keyword arguments, plain JSON (paths as strings)."""
    needs_metrics: bool
    """True if the figures read ``metrics.json`` (submit the job only after it is written)."""


class Plant:
    """The plant-specific part of one run (built per run from its :class:`RunSpec`).

    Subclasses set the class attributes and implement the methods; the base class holds what
    every plant shares (the per-network record columns, the latency statistics).
    """

    name: ClassVar[str] = ""
    """The kind's registered name (``plant.kind``)."""
    params_type: ClassVar[type] = object
    """The dataclass of its ``plant.*`` config."""
    task_types: ClassVar[tuple[type, ...]] = ()
    """The task configs (``task.*`` dataclasses) it runs."""
    modes: ClassVar[tuple[str, ...]] = ("sim",)
    """The run modes it supports (``sim``, ``ppo``, ``serial``)."""
    axis_names: ClassVar[tuple[str, ...]] = ()
    """One name per controlled axis (network of a spiking controller): the suffix of the
    trajectory columns a controller records per network (``state_x``); ``("",)`` for one
    unnamed network (``state``)."""
    obs_dim: ClassVar[int] = 0
    """Length of its env's observation."""
    episodic: ClassVar[bool] = False
    """Scored by its episodes' returns (CartPole), not by a position error."""
    columns: ClassVar[tuple[str, ...]] = ()
    """The standard columns of its ``trajectory.csv``, in file order."""
    metric_keys: ClassVar[tuple[str, ...]] = ()
    """The keys its ``metrics.json`` always has."""

    def __init__(self, spec: RunSpec):
        self.spec = spec

    # --- the run's configuration -----------------------------------------------------------
    @classmethod
    def check(cls, spec: RunSpec) -> None:
        """Refuse (``ValueError``, one line) a spec this plant cannot run."""
        if not isinstance(spec.plant, cls.params_type):
            raise ValueError(f"plant.kind={cls.name!r} takes {cls.params_type.__name__} "
                             f"parameters, not {type(spec.plant).__name__}")
        if not isinstance(spec.task, cls.task_types):
            allowed = [t.__name__ for t in cls.task_types]
            raise ValueError(f"the {cls.name} plant runs the task configs {allowed}, not "
                             f"{type(spec.task).__name__} (choose a task for it, e.g. "
                             f"task={cls.default_task()})")
        if spec.mode not in cls.modes:
            raise ValueError(f"mode={spec.mode!r}: the {cls.name} plant runs in mode "
                             f"{' or '.join(cls.modes)} only")

    @classmethod
    def default_task(cls) -> str:
        """The ``task=`` option that fits this plant (named in errors)."""
        return cls.name

    @classmethod
    def metrics_params(cls, plant: Any, task: Any, values: Mapping[str, Any]) -> MetricsParams:
        """The evaluation parameters of a run from the ``eval.*`` ``values`` (the fields the
        plant decides are its own: the sample rate, one sample per control period)."""
        return MetricsParams(**{**values, "fs_hz": 1.0 / plant.control_period_s})

    # --- one run -----------------------------------------------------------------------------
    def warm_kernels(self) -> None:
        """Compile (or load from numba's cache) the compiled kernels its env runs, before the
        first timed step (default: none)."""

    def halt(self, env: Any, reason: str) -> None:
        """Make the plant safe the moment the closed loop stops stepping it, before any
        output is written; ``reason``: why it stopped (``completed``, ``interrupted``,
        ``error``: :data:`snnctl.loop.core.STOP_COMPLETED` ...). Nothing for a simulation (the
        default); a real plate is levelled."""

    def make_env(self, run_dir: Path | None) -> Any:
        """The run's env (Gymnasium API)."""
        raise NotImplementedError

    def env_action(self, action: np.ndarray) -> Any:
        """The env's action from a controller's action for one env."""
        raise NotImplementedError

    def controller_rewards(self, reward: float, info: Mapping[str, Any]) -> np.ndarray:
        """(1, N) what a controller's ``observe`` takes as this step's env rewards."""
        raise NotImplementedError

    def zero_obs(self) -> np.ndarray:
        """An observation of its env's shape, all zeros: for a controller's warm-up."""
        return np.zeros(self.obs_dim, dtype=np.float32)

    def zero_rewards(self) -> np.ndarray:
        """(1, N) env rewards of nothing (what :meth:`controller_rewards` gives): for a
        controller's warm-up."""
        return np.zeros((1, len(self.axis_names)))

    def row(self, step: int, obs: np.ndarray, action: np.ndarray, obs_next: np.ndarray,
            reward: float, info: Mapping[str, Any], terminated: bool, truncated: bool
            ) -> dict[str, Any]:
        """The plant's columns of one step's trajectory row (the loop adds ``decision_us``,
        ``episode``, ``failed`` and the controller's record)."""
        raise NotImplementedError

    def record_columns(self, record: Mapping[str, np.ndarray]) -> dict[str, Any]:
        """A controller's record of one step (``(1,)`` arrays per plate, ``(1, N)`` per
        network: :meth:`snnctl.controllers.base.ControllerKind.record`) as trajectory
        columns: ``key`` for a per-plate value, ``key_<axis>`` for a per-network one."""
        out: dict[str, Any] = {}
        for key, value in record.items():
            a = np.asarray(value)
            if a.ndim == 1:
                out[key] = a[0].item()
                continue
            for k, axis in enumerate(self.axis_names):
                out[f"{key}_{axis}" if axis else key] = a[0, k].item()
        return out

    def summary(self, row: Mapping[str, Any]) -> dict[str, float]:
        """Per-step values the progress display averages (names without ``/``) and
        TensorBoard plots."""
        raise NotImplementedError

    def metrics(self, traj: Mapping[str, np.ndarray], meta: dict[str, Any]) -> dict[str, Any]:
        """``metrics.json`` of a run (``meta`` holds the run's description)."""
        raise NotImplementedError

    def latency(self, traj: Mapping[str, np.ndarray]) -> dict[str, float | None]:
        """``decision_us_<stat>`` of the trajectory's timed decisions (None: not finite)."""
        lat = np.asarray(traj.get("decision_us", []), dtype=np.float64)
        stats = latency_stats_us(lat, self.spec.metrics.latency_percentiles)
        return {f"decision_us_{k}": (v if np.isfinite(v) else None) for k, v in stats.items()}

    def plot_job(self, run_dir: Path) -> PlotJob:
        """The job that draws the run's figures into ``run_dir / "plots"``."""
        raise NotImplementedError

    # --- figures (run in the plot worker) ----------------------------------------------------
    @classmethod
    def draw(cls, **kwargs: Any) -> list[Path]:
        """Draw a run's figures (:meth:`plot_job`'s keyword arguments); returns the PNGs."""
        raise NotImplementedError

    @classmethod
    def warm_up(cls) -> None:
        """Draw this plant's figures of a made-up run in memory (fonts, caches), so that the
        plot worker draws the real ones fast."""


PLANTS: Registry[type[Plant]] = Registry("plant.kind")
"""The plant kinds by name; the built-in ones are imported when first looked up."""
PLANTS.register("plate", "snnctl.plants.plate:PlatePlant")
PLANTS.register("beam", "snnctl.plants.beam:BeamPlant")
PLANTS.register("cartpole", "snnctl.plants.cartpole:CartPolePlant")


def plant_of(spec: RunSpec) -> Plant:
    """The plant of a run (its kind, ``spec.plant_kind``, checked against the spec)."""
    kind = PLANTS.get(spec.plant_kind)
    kind.check(spec)
    return kind(spec)
