"""A run folder: one controller on one plant for N steps (the closed loop, :mod:`snnctl.loop`),
written into its folder.

Library code: it takes a typed :class:`~snnctl.spec.RunSpec` (the CLI builds it from Hydra's
config) and a run folder, and writes there

* ``trajectory.csv`` — one row per control step (the plant's columns and what the controller
  recorded: :mod:`snnctl.plants`),
* ``metrics.json`` — the plant's metrics with their parameters, and the run's description,
* ``checkpoint.pt`` — controller, plant, RNG state and the trajectory so far, atomically,
  every ``checkpoint_every`` steps and at the end (:class:`~snnctl.runs.checkpoint.
  Checkpoint`: plain data only; loading one never runs code from the file),
* ``tb/`` — TensorBoard events, ``plots/`` — the plant's figures.

Ctrl-C or SIGTERM: the step in progress completes, then the checkpoint, the trajectory so
far and ``metrics.json`` with ``completed: false`` are written and :class:`RunInterrupted`
is raised. :func:`resume` continues from the checkpoint; the resumed trajectory and weights
equal an uninterrupted run's bit for bit.

When the ball leaves the plate (simulation) the episode ends as a failure: the plate is reset
to a new start, the learner keeps its weights, and the run goes on (``episode`` column,
``failures`` metric).
"""

from __future__ import annotations

import dataclasses
import logging
import signal
import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from snnctl.common import jit
from snnctl.common.io import CheckpointError, one_line
from snnctl.controllers.base import CONTROLLERS, Controller, ControllerKind
from snnctl.loop.core import Callback, ClosedLoop, LoopOptions, LoopState, Recorder
from snnctl.loop.progress import Progress
from snnctl.loop.signals import Signals
from snnctl.metrics import incomplete_metrics
from snnctl.plants.base import Plant, plant_of
from snnctl.runfiles import (
    METRICS_FILE,
    RASTERS_FILE,
    TRAJECTORY_FILE,
    read_snapshot,
    snapshot_dir,
    write_metrics_json,
    write_snapshot_record,
    write_trajectory_csv,
)
from snnctl.runs.checkpoint import (
    CHECKPOINT_FILE,
    Checkpoint,
    checkpoint_path,
    read_checkpoint,
    save_checkpoint,
)
from snnctl.runs.plot_worker import PlotWorker, run_plot_job
from snnctl.runs.tensorboard import RunLogger, TensorBoard
from snnctl.spec import RunSpec

log = logging.getLogger("snnctl")

EXIT_SIGINT = 130
"""Exit status of a run interrupted by Ctrl-C (128 + SIGINT)."""
EXIT_SIGTERM = 143
"""Exit status of a run interrupted by SIGTERM (128 + SIGTERM)."""
TB_DIR = "tb"
"""TensorBoard's folder in a run folder."""


class RunInterrupted(RuntimeError):
    """The run stopped early on a signal; its checkpoint and partial outputs are on disk."""

    def __init__(self, run_dir: Path, step: int, signum: int):
        self.run_dir, self.step, self.signum = run_dir, step, signum
        name = signal.Signals(signum).name
        super().__init__(f"{name}: run stopped at step {step}; outputs saved in {run_dir}. "
                         f"Resume with: snnctl resume={run_dir}")

    @property
    def exit_code(self) -> int:
        return EXIT_SIGTERM if self.signum == signal.SIGTERM else EXIT_SIGINT


# ----------------------------------------------------------------------------------------
# controllers
def kind_of(spec: RunSpec) -> ControllerKind:
    """The controller kind of ``spec``, checked against it."""
    kind = CONTROLLERS.get(spec.controller)
    kind.check(spec)
    return kind


def with_checkpoint_config(spec: RunSpec) -> RunSpec:
    """``spec`` whose controller config is that of ``spec.checkpoint`` (the network and rule a
    BDM-SNN was trained with, but for its run-only fields given now): the kind says which;
    the fields where the run's config differed are logged."""
    kind = kind_of(spec)
    if not spec.checkpoint or kind.model_files:
        return spec
    where = checkpoint_path(spec.checkpoint)
    saved = read_checkpoint(spec.checkpoint)
    if saved.controller_name != spec.controller:
        return spec                      # build_controller says what is wrong
    try:
        adopted, differ = kind.with_checkpoint_config(spec, saved.controller)
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(where, f"its controller config cannot be read: "
                                     f"{one_line(exc)[:300]}") from None
    if differ:
        log.info("checkpoint %s: the controller's config is the checkpoint's (this run's "
                 "differed in %s)", where, differ)
    return adopted


def build_controller(spec: RunSpec, run_dir: Path | None = None) -> Controller:
    """The controller of ``spec``: fresh weights (a kind that trains at construction writes
    into ``run_dir``), or those of ``spec.checkpoint`` (a snnctl checkpoint, or a model file
    of the kind's own). A checkpoint that cannot be loaded is a :class:`CheckpointError`,
    raised before anything is written."""
    kind = kind_of(spec)
    if not spec.checkpoint:
        return kind.build(spec, run_dir)
    if kind.model_files:
        return kind.load_model(spec, Path(spec.checkpoint))
    saved = read_checkpoint(spec.checkpoint)
    where = checkpoint_path(spec.checkpoint)
    if saved.controller_name != spec.controller:
        raise CheckpointError(where, f"holds a {saved.controller_name!r} controller, not "
                                     f"{spec.controller!r} (controller=)")
    ctrl = kind.restore(dataclasses.replace(spec, checkpoint=None))
    load_controller_state(ctrl, saved.controller, where)
    return ctrl


def load_controller_state(ctrl: Controller, state: dict[str, Any], where: Path) -> None:
    """``ctrl.load_state_dict(state)``; a state that does not fit is a
    :class:`CheckpointError` of ``where``."""
    try:
        ctrl.load_state_dict(state)
    except (KeyError, TypeError, ValueError, RuntimeError, IndexError, AttributeError) as exc:
        detail = one_line(exc) if not isinstance(exc, KeyError) else f"no entry {exc}"
        raise CheckpointError(where, f"its controller state does not fit this "
                                     f"{getattr(ctrl, 'name', '')!s} controller: "
                                     f"{detail[:300]}") from None


def load_trained(path: str | Path, controller: str = "bdm_snn",
                 **config_changes: Any) -> tuple[Controller, Checkpoint]:
    """The trained ``controller`` of a run folder (or its ``checkpoint.pt``) with its state,
    and the checkpoint; built from the run's own spec (its checkpoint's controller config,
    with ``config_changes``, e.g. ``backend="reference"``). Read without running code from
    the file; anything wrong is a :class:`~snnctl.common.io.CheckpointError` naming it."""
    where = checkpoint_path(path)
    ck = read_checkpoint(path)
    if ck.controller_name != controller:
        raise CheckpointError(where, f"holds a {ck.controller_name!r} controller, not "
                                     f"controller={controller}")
    spec = dataclasses.replace(ck.spec, checkpoint=None)
    if config_changes:
        try:
            spec = dataclasses.replace(spec, controller_config=dataclasses.replace(
                spec.controller_config, **config_changes))
        except (TypeError, ValueError) as exc:
            raise CheckpointError(where, f"its {controller} config is not usable: "
                                         f"{one_line(exc)[:300]}") from None
    try:
        ctrl = kind_of(spec).restore(spec)
    except ValueError as exc:
        raise CheckpointError(where, f"its controller cannot be built: {one_line(exc)[:300]}"
                              ) from None
    load_controller_state(ctrl, ck.controller, where)
    return ctrl, ck


def run_meta(spec: RunSpec, ctrl: Controller, kind: ControllerKind) -> dict[str, Any]:
    """What ``metrics.json`` says about the controller: its kind's meta and the training it
    had before the run's first step, ``train_env_steps`` (summed over all training plates)
    and ``train_wall_s`` (s): 0 for fresh weights, from a snapshot's record when it starts
    from one (a training phase, a learning curve) or from the kind's own record (a PPO
    model), ``None`` (not known) for a checkpoint without a record (e.g. a run folder)."""
    meta = dict(kind.meta(ctrl))
    if "train_env_steps" in meta:
        return meta
    if not spec.checkpoint:
        return {**meta, "train_env_steps": 0, "train_wall_s": 0.0}
    folder = Path(spec.checkpoint)
    snap = read_snapshot(folder if folder.is_dir() else folder.parent)
    if snap is not None:
        return {**meta, "train_env_steps": snap.env_steps, "train_wall_s": snap.wall_s}
    return {**meta, "train_env_steps": None, "train_wall_s": None}


# ----------------------------------------------------------------------------------------
# runs
def _refuse_taken(run_dir: Path) -> None:
    for name in (METRICS_FILE, CHECKPOINT_FILE, TRAJECTORY_FILE):
        if (run_dir / name).exists():
            raise ValueError(f"run folder {run_dir} already holds a run ({name}); a run never "
                             f"overwrites another's folder: choose a new hydra.run.dir, or "
                             f"resume={run_dir}")


def run(spec: RunSpec, run_dir: Path) -> dict[str, Any]:
    """Run ``spec`` into the (new) folder ``run_dir``; returns the metrics.

    Raises ``ValueError`` if ``run_dir`` already holds another run's outputs, and
    :class:`RunInterrupted` after saving everything when a signal stopped the run.
    """
    run_dir = Path(run_dir)
    _refuse_taken(run_dir)
    plant = plant_of(spec)
    kind = kind_of(spec)
    if kind.runs_as_training(plant.episodic):
        return _training_as_run(spec, run_dir, plant, kind)
    spec = with_checkpoint_config(spec)
    with _plot_worker(spec) as plots:
        ctrl = build_controller(spec, run_dir)  # a checkpoint is read before anything is written
        compile_s = warm_up(plant, kind, ctrl)
        env = plant.make_env(run_dir)
        try:
            obs, _ = env.reset(seed=spec.seed)   # (a port that cannot open: nothing written)
            run_dir.mkdir(parents=True, exist_ok=True)
            ctrl.reset(batch=1, seed=spec.seed)
            parts = _Parts(env, ctrl, kind, plant, compile_s)
            return _Session(spec, run_dir, parts, LoopState(obs=np.asarray(obs)), Recorder(),
                            0.0, plots).run()
        finally:
            env.close()


def resume(path: str | Path, spec_override: RunSpec | None = None) -> dict[str, Any]:
    """Continue the interrupted run whose folder (or checkpoint) is ``path``, in its folder.

    The checkpoint is read without running code from it (:func:`read_checkpoint`); one that
    cannot be loaded, or whose controller or env state does not fit, is a
    :class:`~snnctl.common.io.CheckpointError` raised before anything is written.
    """
    where = checkpoint_path(path)
    ck = read_checkpoint(path)
    run_dir = where.parent
    spec: RunSpec = spec_override or ck.spec
    if ck.completed:
        raise ValueError(f"resume={str(path)!r}: that run completed all {spec.steps} steps; "
                         f"nothing to resume")
    plant, kind = plant_of(spec), kind_of(spec)
    ctrl = kind.restore(dataclasses.replace(spec, checkpoint=None))
    load_controller_state(ctrl, ck.controller, where)
    with _plot_worker(spec) as plots:
        compile_s = warm_up(plant, kind, ctrl)
        env = plant.make_env(run_dir)
        try:
            env.reset(seed=spec.seed)
            try:
                _restore_env(env, ck.env)
            except (ValueError, KeyError, TypeError) as exc:
                raise CheckpointError(where, f"its env state does not fit this run's env: "
                                             f"{one_line(exc)[:300]}") from None
            recorder = Recorder({k: list(v) for k, v in ck.trajectory.items()})
            episodes = np.asarray(ck.trajectory.get("episode", []), dtype=np.int64)
            state = LoopState(obs=np.asarray(ck.obs), step=ck.step, episode=ck.episode,
                              episode_step=int(np.count_nonzero(episodes == ck.episode)))
            parts = _Parts(env, ctrl, kind, plant, compile_s)
            return _Session(spec, run_dir, parts, state, recorder, ck.wall_s, plots).run()
        finally:
            env.close()


def warm_up(plant: Plant, kind: ControllerKind, ctrl: Controller) -> float:
    """Compile (or load from numba's cache) the plant's and the controller's kernels before
    the first timed step (the controller's on a copy); returns how long it took, s
    (``compile_s`` of ``metrics.json``)."""
    t0 = time.perf_counter()
    with jit.compile_phase("snnctl's kernels (the plant's and the controller's)"):
        plant.warm_kernels()
        kind.warm_up(ctrl, plant.zero_obs(), plant.zero_rewards())
    return time.perf_counter() - t0


class _Parts(NamedTuple):
    """What a session runs: the env, the controller and their kinds."""

    env: Any
    ctrl: Controller
    kind: ControllerKind
    plant: Plant
    compile_s: float
    """Time the kernels took to compile (or load) before the first step, s."""


def _plot_worker(spec: RunSpec) -> PlotWorker:
    """The run's plot worker, started before the controller and env are built (so that it has
    imported the plotting stack by the end of a short run). Without ``spec.plots`` it draws
    nothing; a real plate's (``mode="serial"``) starts no process: nothing competes with its
    real-time loop, and its figures are drawn in process once the plate is done."""
    return PlotWorker(spec.plant_kind, start=spec.plots and spec.mode != "serial")


def _stateful(env: Any) -> Any:
    """The env (or, inside wrappers, the innermost env) that has ``get_state`` (None: none)."""
    for candidate in (env, env.unwrapped):
        if hasattr(candidate, "get_state") and hasattr(candidate, "set_state"):
            return candidate
    return None


def _env_state(env: Any) -> Any:
    """The env's state as plain data (None: an env without one, e.g. a real plate)."""
    holder = _stateful(env)
    return None if holder is None else holder.get_state()


def _restore_env(env: Any, state: Any) -> None:
    holder = _stateful(env)
    if holder is not None:
        holder.set_state(state)
    elif state is not None:
        raise ValueError(f"{type(env.unwrapped).__name__} has no state to restore")


class _Checkpoints(Callback):
    """A session's periodic checkpoints and its snapshots."""

    def __init__(self, session: _Session):
        self.session = session
        self.snapshots = set(session.spec.snapshot_steps)

    def on_step(self, loop: ClosedLoop, row: Any) -> None:
        spec, step = self.session.spec, loop.state.step
        if step in self.snapshots:
            self.session.save_snapshot()
        if spec.checkpoint_every and step % spec.checkpoint_every == 0 and step < spec.steps:
            self.session.save_checkpoint(completed=False)


class _Session:
    """One run (or resumed segment) of a run folder: the loop with its callbacks, and the
    folder's outputs."""

    def __init__(self, spec: RunSpec, run_dir: Path, parts: _Parts, state: LoopState,
                 recorder: Recorder, wall_s: float, plots: PlotWorker):
        env, ctrl, kind, plant = parts.env, parts.ctrl, parts.kind, parts.plant
        self.spec, self.run_dir, self.env, self.ctrl = spec, run_dir, env, ctrl
        self.kind, self.plant, self.rec, self.plots = kind, plant, recorder, plots
        self.compile_s = parts.compile_s
        self.wall_before_s = float(wall_s)
        """Wall time of the run's earlier segments (a resumed run), s."""
        self.t_start = time.perf_counter()
        self.signals = Signals()
        options = LoopOptions(steps=spec.steps, episodes=spec.episodes,
                              episode_steps=spec.episode_steps)
        self.loop = ClosedLoop(env, ctrl, kind, plant, options, state)

    def run(self) -> dict[str, Any]:
        spec, loop = self.spec, self.loop
        tb = RunLogger(self.run_dir / TB_DIR, spec, purge_step=loop.state.step,
                       controller=self.ctrl)
        progress = Progress(spec.steps, f"{spec.mode}:{spec.controller}", spec.progress,
                            spec.log_every, self.plant.summary)
        loop.callbacks = [self.rec, TensorBoard(tb, self.plant.summary), progress,
                          _Checkpoints(self), self.signals]
        self.t_start = time.perf_counter()
        try:
            try:
                with self.signals.installed():
                    completed = loop.run()
            except BaseException:
                # A link fault, a second Ctrl-C, a bug: keep everything recorded so far.
                self._save_partial(tb)
                raise
            self.save_checkpoint(completed=completed)
            metrics = self._write_outputs(completed, tb)
        finally:
            progress.close()
            tb.close()
        if self.signals.signum is not None and not completed:
            raise RunInterrupted(self.run_dir, loop.state.step, self.signals.signum)
        return metrics

    # ---------------------------------------------------------------------------------
    def wall_s(self) -> float:
        """Wall time of the run's steps so far, all segments, s."""
        return self.wall_before_s + (time.perf_counter() - self.t_start)

    def save_checkpoint(self, completed: bool, path: Path | None = None) -> None:
        s = self.loop.state
        save_checkpoint(path or self.run_dir / CHECKPOINT_FILE, Checkpoint(
            spec=self.spec, step=s.step, episode=s.episode, completed=completed,
            controller_name=self.spec.controller, controller=self.ctrl.state_dict(),
            env=_env_state(self.env), obs=s.obs, trajectory=self.rec.arrays(),
            config_text=self.spec.config_text, wall_s=self.wall_s()))

    def save_snapshot(self) -> None:
        """``snapshots/<step>/``: the checkpoint of this step and ``snapshot.json``."""
        step = self.loop.state.step
        folder = snapshot_dir(self.run_dir, step)
        wall_s = self.wall_s()
        self.save_checkpoint(completed=step >= self.spec.steps, path=folder / CHECKPOINT_FILE)
        write_snapshot_record(folder, controller=self.spec.controller, seed=self.spec.seed,
                              budget=step, env_steps=step, wall_s=wall_s)

    def _save_partial(self, tb: RunLogger) -> None:
        """Best effort after a failure: checkpoint, trajectory and metrics (completed false)."""
        try:
            self.save_checkpoint(completed=False)
        except Exception as exc:  # noqa: BLE001 - never mask the original error
            log.error("could not write the checkpoint: %s", exc)
        try:
            self._write_outputs(False, tb)
        except Exception as exc:  # noqa: BLE001 - never mask the original error
            log.error("could not write the run outputs: %s", exc)

    def _write_outputs(self, completed: bool, tb: RunLogger) -> dict[str, Any]:
        """trajectory.csv, metrics.json, TensorBoard's final scalars and (a completed run)
        the figures, drawn by the worker while the metrics are computed."""
        spec, plant = self.spec, self.plant
        traj = self.rec.arrays()
        write_trajectory_csv(self.run_dir / TRAJECTORY_FILE, traj, plant.columns)
        tb.save_rasters(self.run_dir / RASTERS_FILE)
        job = plant.plot_job(self.run_dir) if completed and spec.plots else None
        if job is not None and not job.needs_metrics:
            self.plots.submit(job)
        meta = {"seed": spec.seed, "controller": spec.controller, "mode": spec.mode,
                "plant_kind": spec.plant_kind, "completed": completed,
                "env_steps": len(self.rec),
                "failures": int(np.sum(traj["failed"])) if len(self.rec) else 0,
                "wall_s": self.wall_s(), "compile_s": self.compile_s,
                **run_meta(spec, self.ctrl, self.kind)}
        link = getattr(self.env.unwrapped, "link_stats", None)
        if link is not None:
            meta["link"] = link() if callable(link) else link
        try:
            metrics = plant.metrics(traj, meta)
        except ValueError as exc:
            if completed:
                raise
            metrics = {**incomplete_metrics(meta, len(self.rec), str(exc), plant.metric_keys),
                       "params": spec.metrics.to_dict()}
        write_metrics_json(self.run_dir / METRICS_FILE, metrics, plant.metric_keys)
        tb.log_final(metrics)
        if job is not None:
            if job.needs_metrics:
                self.plots.submit(job)
            self.plots.wait()
        return metrics


def _training_as_run(spec: RunSpec, run_dir: Path, plant: Plant,
                     kind: ControllerKind) -> dict[str, Any]:
    """A controller whose run on an episodic plant is its own training (PPO on CartPole):
    every training step is a trajectory row, the metrics are the plant's, the model goes to
    the run folder. Such a run has no checkpoint: it is not resumed but run again."""
    if spec.checkpoint:
        raise ValueError(f"checkpoint= with controller={spec.controller}: its run on the "
                         f"{spec.plant_kind} plant is its training; there is nothing to start "
                         f"from")
    run_dir.mkdir(parents=True, exist_ok=True)
    rec = Recorder()
    t0 = time.perf_counter()
    extra = kind.train_as_run(spec, rec.keep, spec.episodes or spec.steps, run_dir)
    wall = time.perf_counter() - t0
    traj = rec.arrays()
    write_trajectory_csv(run_dir / TRAJECTORY_FILE, traj, plant.columns)
    meta = {"seed": spec.seed, "controller": spec.controller, "mode": spec.mode,
            "plant_kind": spec.plant_kind, "completed": True, "env_steps": len(rec),
            "training_wall_s": wall, "failures": int(np.sum(traj.get("failed", []))),
            **extra}
    metrics = plant.metrics(traj, meta)
    write_metrics_json(run_dir / METRICS_FILE, metrics, plant.metric_keys)
    if spec.plots:
        job = plant.plot_job(run_dir)
        run_plot_job(job)
    return metrics
