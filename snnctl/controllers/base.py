"""The controller protocol, what a kind of controller owns, and the registry of kinds.

A controller maps a batch of observations to a batch of actions (the plate's: ``(B, 4)`` =
``[x_m, y_m, vx_m_s, vy_m_s]`` to ``(B, 2)`` tilts as fractions of ``max_tilt_rad`` in
[-1, 1]). After each step the closed loop hands it the step's outcome through
:meth:`Controller.observe` (the next observation, the env's rewards, ``info``, whether the
episode terminated); online learners learn from it.

A *controller kind* (``controller=<name>``: :data:`CONTROLLERS`) owns what differs between
controllers: its config dataclass, how it is built (fresh, restored from a checkpoint's state,
or loaded from a model file of its own), whether it learns, which plants it runs on, what it
records per step (the trajectory's controller columns) and what a run's ``metrics.json`` says
about it. The loop, the run folders and the experiments call the kind; they never ask which
controller it is.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np

from snnctl.common.registry import Registry
from snnctl.spec import RunSpec


@runtime_checkable
class Controller(Protocol):
    """What the closed loop, the evaluators and the serial plate call."""

    name: str
    """Short name used in run folders and reports (its kind's: ``"bdm_snn"``, ``"lqr"``)."""

    def reset(self, batch: int = 1, seed: int | None = None) -> None:
        """Start new episodes for ``batch`` plates; learned weights are kept."""

    def predict(self, obs: np.ndarray) -> np.ndarray:
        """Actions ``(B, ...)`` for observations ``(B, ...)``."""

    def observe(self, obs_next: np.ndarray, env_reward: np.ndarray, info: Mapping[str, Any],
                terminated: np.ndarray) -> None:
        """The outcome of the step after the last :meth:`predict`: the next observations
        ``(B, ...)``, the env's rewards ``(B, N)`` (the plate's per axis), ``info`` and the
        ``(B,)`` terminated flags; learners learn."""

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to reproduce the controller exactly (weights, rule state, RNG)."""

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned."""


class ControllerKind:
    """A kind of controller (module docstring). Subclasses set the class attributes and
    :meth:`build`; the other methods' defaults fit a controller that neither learns nor
    records anything of its own."""

    name: ClassVar[str] = ""
    """``controller=<name>``."""
    config_type: ClassVar[type | None] = None
    """The dataclass of its ``controller.*`` fields (None: it has none)."""
    learns: ClassVar[bool] = False
    """It learns from rewards (so it can be trained, and has learning curves)."""
    plants: ClassVar[tuple[str, ...] | None] = None
    """The plant kinds it runs on (None: every plant)."""
    own_trainer: ClassVar[bool] = False
    """It trains with a trainer of its own (:meth:`train`), not in the closed loop."""
    model_files: ClassVar[bool] = False
    """``checkpoint=`` names a model file of its own format (:meth:`load_model`), not a
    snnctl checkpoint (:meth:`restore` and the checkpoint's state)."""

    def build(self, spec: RunSpec, run_dir: Path | None) -> Controller:
        """The controller of ``spec`` with fresh weights (a kind that trains at construction,
        PPO, trains here and may write into ``run_dir``)."""
        raise NotImplementedError

    def restore(self, spec: RunSpec) -> Controller:
        """A controller of ``spec`` for a checkpoint's state to be loaded into (nothing is
        trained or written)."""
        return self.build(spec, None)

    def load_model(self, spec: RunSpec, path: Path) -> Controller:
        """The controller in a model file of this kind's own format at ``path`` (a run
        folder or file); only for a kind with :attr:`model_files`."""
        raise NotImplementedError(f"controller={self.name} is loaded from snnctl checkpoints")

    def with_checkpoint_config(self, spec: RunSpec, state: Mapping[str, Any]
                               ) -> tuple[RunSpec, list[str]]:
        """``spec`` with the controller config that a checkpoint's controller ``state`` was
        made with, and the fields in which ``spec``'s differed (default: unchanged)."""
        return spec, []

    def learning_config(self, config: Any, flag: bool) -> Any:
        """Its config with online learning on or off (default: the config unchanged)."""
        return config

    def training_key(self, spec: RunSpec, seed: int, budgets: tuple[int, ...]) -> tuple:
        """What decides the outcome of :meth:`train` (the cache key's material)."""
        raise NotImplementedError(f"controller={self.name} is trained in the closed loop")

    def train(self, spec: RunSpec, seed: int, budgets: tuple[int, ...], entry: Path) -> None:
        """Train from fresh weights with ``seed`` up to the largest of ``budgets``, with a
        snapshot at each (``snapshots/<budget>/`` of ``entry``); only with
        :attr:`own_trainer`."""
        raise NotImplementedError(f"controller={self.name} is trained in the closed loop")

    def warm_up(self, controller: Controller, obs: np.ndarray, env_reward: np.ndarray) -> None:
        """Compile (or load from numba's cache) what its decisions and learning run, on a copy
        of ``controller`` that decides on ``obs`` (one observation) and learns from
        ``env_reward`` ((1, N)), so that no timed decision includes it; the controller
        itself is left as it is (default: nothing to compile)."""

    def is_learning(self, controller: Controller) -> bool:
        """Its online learning is on (default: it has none)."""
        return False

    def set_learning(self, controller: Controller, flag: bool) -> None:
        """Switch its online learning on or off (a kind that does not learn: nothing)."""

    def record(self, controller: Controller) -> dict[str, np.ndarray]:
        """What it saw and did on the last step, for the trajectory: ``(B,)`` arrays per
        plate and ``(B, N)`` per network (:meth:`snnctl.plants.base.Plant.record_columns`
        names the columns). Default: nothing."""
        return {}

    def meta(self, controller: Controller) -> dict[str, Any]:
        """What a run's ``metrics.json`` states about the controller (default: nothing)."""
        return {}

    def runs_as_training(self, episodic: bool) -> bool:
        """Its run on a plant (``episodic``: scored by episodes) is its own training
        (:meth:`train_as_run`) rather than the closed loop (default: never)."""
        return False

    def train_as_run(self, spec: RunSpec, on_row: Callable[[dict[str, Any]], None],
                     max_episodes: int, run_dir: Path) -> dict[str, Any]:
        """Train, every step going to ``on_row`` as a trajectory row, saving the model into
        ``run_dir``; returns what ``metrics.json`` adds about the training."""
        raise NotImplementedError(f"controller={self.name} runs in the closed loop")

    def check(self, spec: RunSpec) -> None:
        """Refuse (``ValueError``, one line) a spec this controller cannot run."""
        if self.plants is not None and spec.plant_kind not in self.plants:
            raise ValueError(f"controller={self.name!r} runs on the plant kinds "
                             f"{list(self.plants)}, not {spec.plant_kind!r}")
        if spec.train.steps > 0 and not self.learns:
            raise ValueError(f"train.steps={spec.train.steps}: controller={self.name!r} does "
                             f"not learn")


CONTROLLERS: Registry[ControllerKind] = Registry("controller")
"""The controller kinds by name; the built-in ones are imported when first looked up."""
CONTROLLERS.register("bdm_snn", "snnctl.controllers.bdm_snn:KIND")
CONTROLLERS.register("region_policy", "snnctl.controllers.region_policy:KIND")
CONTROLLERS.register("pd", "snnctl.baselines.classical:PD_KIND")
CONTROLLERS.register("lqr", "snnctl.baselines.classical:LQR_KIND")
CONTROLLERS.register("ppo", "snnctl.baselines.ppo_kind:KIND")
