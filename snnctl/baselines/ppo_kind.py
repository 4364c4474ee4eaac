"""``controller=ppo``: stable-baselines3 PPO as a controller kind.

Built fresh, PPO trains (``ppo.total_timesteps`` env steps on the run's plate, :func:`snnctl.
baselines.ppo.train_ppo`), or takes the model trained for the same (plant, task, PPO config)
from ``ppo_cache_dir``; loaded, it reads a PPO run folder's ``ppo_model.zip`` or a model file
with snnctl's own reader (nothing unpickled, sizes checked first).

The cache holds only entries snnctl wrote (:mod:`snnctl.common.cache_entries`: each model with
a record of its SHA-256); a model without a record, or whose bytes are not the recorded ones,
is ignored (logged) and PPO trains again. A cached model is read like any handed-in file, and
the run's ``ppo_model.zip`` is written fresh from its weights (:func:`snnctl.baselines.ppo.
save_model`), never copied: no byte of a file from outside reaches the run folder.

On an episodic plant (CartPole) a PPO run is its training: every training step is a
trajectory row and the episodes' returns score it (:meth:`PPOKind.train_as_run`).

This module is light (the schema and the registry read it at start-up); stable-baselines3
(about 0.3 s to import) is imported by the methods that train or load a model.
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, cast

from snnctl.baselines.ppo_config import MODEL_FILE
from snnctl.common import cache_entries
from snnctl.common.io import CheckpointError
from snnctl.common.locks import cache_lock
from snnctl.common.terminal import want_bar
from snnctl.controllers.base import Controller, ControllerKind
from snnctl.spec import RunSpec

if TYPE_CHECKING:  # (for annotations only: importing it imports SB3)
    from snnctl.baselines.ppo import PPOController

log = logging.getLogger("snnctl")

CACHE_KEY_CHARS = 16
"""Hex digits of the SHA-256 of (plant, task, PPO config) in a cached model's file name."""


def ppo_cache_path(spec: RunSpec) -> Path | None:
    """Where the PPO model trained for ``spec``'s (plant, task, ppo config) is cached (None:
    no ``ppo_cache_dir``)."""
    if not spec.ppo_cache_dir:
        return None
    key = hashlib.sha256(repr((spec.plant, spec.task, spec.ppo)).encode()).hexdigest()
    return Path(spec.ppo_cache_dir) / f"ppo_{key[:CACHE_KEY_CHARS]}.zip"


def cached_model(spec: RunSpec, cache: Path | None) -> PPOController | None:
    """The model cached for ``spec`` at ``cache``, read without unpickling (None: no cache,
    no entry, or an entry that is ignored, logged: not one snnctl wrote, or of another PPO
    config than ``spec.ppo``). A recorded entry that snnctl's reader refuses is a
    :class:`~snnctl.common.io.CheckpointError`."""
    if cache is None:
        return None
    ppo = _sb3()
    data = cache_entries.read_entry(cache, ppo.MAX_MODEL_FILE_BYTES)
    if data is None:
        return None
    ctrl = ppo.PPOController.from_model_data(data, cache, config=spec.ppo, plant=spec.plant,
                                             decision=spec.task)
    if ctrl.config != spec.ppo:
        log.warning("cache: ignoring %s (its PPO config is not this run's); it is made again",
                    cache)
        return None
    return ctrl


def model_path(path: str | Path) -> Path:
    """The model file of a PPO run folder, or ``path`` itself when it is a file."""
    p = Path(path)
    if p.is_dir() and not (p / MODEL_FILE).is_file():
        raise CheckpointError(p, f"no {MODEL_FILE} in this folder (controller=ppo starts "
                                 f"from a PPO run's folder or model file)")
    return p / MODEL_FILE if p.is_dir() else p


def _sb3() -> Any:
    """:mod:`snnctl.baselines.ppo` (imported on first use: stable-baselines3 costs ~0.3 s)."""
    import snnctl.baselines.ppo as ppo  # SB3: heavy, deferred until PPO runs

    return ppo


def _sb3_cartpole() -> Any:
    """:mod:`snnctl.baselines.ppo_cartpole` (imported on first use, as :func:`_sb3`)."""
    import snnctl.baselines.ppo_cartpole as cartpole  # SB3: heavy, deferred until PPO runs

    return cartpole


class PPOKind(ControllerKind):
    """``controller=ppo`` (module docstring)."""

    name: ClassVar[str] = "ppo"
    learns: ClassVar[bool] = True
    plants: ClassVar[tuple[str, ...] | None] = ("plate", "cartpole")
    model_files: ClassVar[bool] = True
    own_trainer: ClassVar[bool] = True

    def check(self, spec: RunSpec) -> None:
        super().check(spec)
        if spec.train.steps > 0:
            raise ValueError(f"train.steps={spec.train.steps}: PPO trains by its own budget, "
                             f"ppo.total_timesteps")
        if spec.ppo is None:
            raise ValueError("controller=ppo needs its ppo config (the ppo group)")

    def build(self, spec: RunSpec, run_dir: Path | None) -> Controller:
        """Train PPO on the run's plant into ``run_dir``, or take the cached model of the same
        settings (one snnctl wrote: :func:`cached_model`), whose weights are saved afresh as
        the run's ``ppo_model.zip``."""
        if run_dir is None:
            raise ValueError("training PPO needs a run folder")
        cache = ppo_cache_path(spec)
        with cache_lock(cache):  # parallel jobs of a sweep: one trains, the others wait for it
            ctrl = cached_model(spec, cache)
            if ctrl is not None:
                _sb3().save_model(ctrl.model, Path(run_dir) / MODEL_FILE, ctrl.config,
                                  training=ctrl.training)
                log.info("PPO: reusing the trained model %s", cache)
                return ctrl
            ctrl = _sb3().train_ppo(spec.plant, spec.task, spec.ppo, run_dir,
                                    progress_bar=want_bar(spec.progress))
            if cache is not None:
                cache_entries.write_entry(cache, (Path(run_dir) / MODEL_FILE).read_bytes())
        return ctrl

    def restore(self, spec: RunSpec) -> Controller:
        """An untrained policy of ``spec.ppo``'s architecture (a checkpoint's weights go in)."""
        return _sb3().PPOController.from_config(spec.ppo, plant=spec.plant, decision=spec.task)

    def load_model(self, spec: RunSpec, path: Path) -> Controller:
        return _sb3().PPOController.load(model_path(path), config=spec.ppo, plant=spec.plant,
                                  decision=spec.task)

    def meta(self, controller: Controller) -> dict[str, Any]:
        """The training its model had (its own record: env steps, wall time; None: a model
        without snnctl's record) and the multiply-accumulates of one decision."""
        ppo = cast("PPOController", controller)
        training = ppo.training or {}
        return {"train_env_steps": training.get("env_steps"),
                "train_wall_s": training.get("wall_s"),
                "macs_per_decision": ppo.macs_per_decision()}

    def training_key(self, spec: RunSpec, seed: int, budgets: tuple[int, ...]) -> tuple:
        return (self.name, spec.plant, spec.task, self._config(spec, seed, budgets), budgets)

    def train(self, spec: RunSpec, seed: int, budgets: tuple[int, ...], entry: Path) -> None:
        """Train from fresh weights up to the largest of ``budgets`` with a snapshot at each
        (stable-baselines3's trainer, not the closed loop), into ``entry``."""
        _sb3().train_ppo(spec.plant, spec.task, self._config(spec, seed, budgets), entry,
                  progress_bar=spec.progress == "bar", snapshots=budgets)

    @staticmethod
    def _config(spec: RunSpec, seed: int, budgets: tuple[int, ...]) -> Any:
        return spec.ppo.replace(seed=seed, total_timesteps=budgets[-1])

    def runs_as_training(self, episodic: bool) -> bool:
        return episodic

    def train_as_run(self, spec: RunSpec, on_row: Callable[[dict[str, Any]], None],
                     max_episodes: int, run_dir: Path) -> dict[str, Any]:
        """On an episodic plant the run is PPO's training (it learns from its training
        episodes, as the SNN learns online): every training step of its ``n_envs`` envs goes
        to ``on_row``; the model is saved into ``run_dir``."""
        model, _ = _sb3_cartpole().train_on_cartpole(spec.plant, spec.task, spec.ppo,
                                                     spec.seed, on_row, max_episodes)
        _sb3().save_model(model, Path(run_dir) / MODEL_FILE, spec.ppo)
        return {"n_envs": spec.ppo.n_envs}


KIND = PPOKind()
"""The registered kind (:data:`snnctl.controllers.base.CONTROLLERS`)."""
