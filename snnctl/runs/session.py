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
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from snnctl.common import jit
from snnctl.common.io import TEMP_SUFFIX, CheckpointError, one_line, remove_stale_temps
from snnctl.common.locks import RUN_LOCK_FILE, folder_lock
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
    read_metrics_json,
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


class OutputError(RuntimeError):
    """A run's file could not be written (a full disk, a quota, permissions): one line naming
    it and what to do; whatever was written before is on disk, and the run resumes from its
    last checkpoint once the cause is gone."""

    exit_code = 2

    def __init__(self, run_dir: Path, exc: OSError):
        self.run_dir = run_dir
        what = Path(str(exc.filename)).name if exc.filename else "a run file"
        if what.startswith(".") and what.endswith(TEMP_SUFFIX):   # an atomic write's
            what = what[1:].rsplit(".", 2)[0]
        super().__init__(f"could not write {what} in {run_dir}: {exc.strerror or exc}; the "
                         f"run's data so far is on disk. Once that is fixed, resume with: "
                         f"snnctl resume={run_dir}")


@contextmanager
def _writing(run_dir: Path) -> Iterator[None]:
    """Writes into ``run_dir``: an ``OSError`` (``ENOSPC``, ``EDQUOT``, ``EFBIG``, ``EACCES``)
    is an :class:`OutputError`."""
    try:
        yield
    except OSError as exc:
        raise OutputError(run_dir, exc) from exc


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


def trained_before(spec: RunSpec) -> dict[str, Any]:
    """What the controller of ``spec`` was trained with before the run's first step:
    ``train_env_steps`` (summed over all training plates) and ``train_wall_s`` (s); 0 for
    fresh weights, from a snapshot's record when it starts from one (a training phase, a
    learning curve), ``None`` (not known) for a checkpoint without a record (e.g. a run
    folder). Read when the run starts and kept in its checkpoint (a resumed run reads no path
    from the file)."""
    if not spec.checkpoint:
        return {"train_env_steps": 0, "train_wall_s": 0.0}
    folder = Path(spec.checkpoint)
    snap = read_snapshot(folder if folder.is_dir() else folder.parent)
    if snap is not None:
        return {"train_env_steps": snap.env_steps, "train_wall_s": snap.wall_s}
    return {"train_env_steps": None, "train_wall_s": None}


def run_meta(ctrl: Controller, kind: ControllerKind, trained: dict[str, Any]
             ) -> dict[str, Any]:
    """What ``metrics.json`` says about the controller: its kind's meta, and the training it
    had before the run's first step (:func:`trained_before`) unless the kind keeps its own
    record (a PPO model)."""
    meta = dict(kind.meta(ctrl))
    return meta if "train_env_steps" in meta else {**meta, **trained}


# ----------------------------------------------------------------------------------------
# runs
def refuse_taken(run_dir: Path) -> None:
    """A ``ValueError`` if ``run_dir`` holds a run's outputs (a run never writes into another's
    folder)."""
    for name in (METRICS_FILE, CHECKPOINT_FILE, TRAJECTORY_FILE):
        if (run_dir / name).exists():
            raise ValueError(f"run folder {run_dir} already holds a run ({name}); a run never "
                             f"overwrites another's folder: choose a new hydra.run.dir, or "
                             f"resume={run_dir}")


@contextmanager
def held(run_dir: Path) -> Iterator[None]:
    """Hold ``run_dir`` for the life of a run (:func:`snnctl.common.locks.folder_lock`: a
    second writer is refused), with the temporary files of a killed earlier writer removed.
    A run that could not start (a ``ValueError``) leaves no folder or lock file it made."""
    made = not run_dir.exists()
    made_lock = not (run_dir / RUN_LOCK_FILE).exists()
    try:
        with folder_lock(run_dir):
            remove_stale_temps(run_dir)
            yield
    except ValueError:
        if made:
            _remove_if_only_lock(run_dir)
        elif made_lock:                      # (nothing of a refused start stays behind)
            (run_dir / RUN_LOCK_FILE).unlink(missing_ok=True)
        raise


def _remove_if_only_lock(run_dir: Path) -> None:
    try:
        if [p.name for p in run_dir.iterdir()] == [RUN_LOCK_FILE]:
            (run_dir / RUN_LOCK_FILE).unlink()
            run_dir.rmdir()
    except OSError:
        pass


def run(spec: RunSpec, run_dir: Path) -> dict[str, Any]:
    """Run ``spec`` into the (new) folder ``run_dir``, held for the life of the run; returns
    the metrics.

    Raises ``ValueError`` if ``run_dir`` already holds another run's outputs or another
    process holds it, :class:`RunInterrupted` after saving everything when a signal stopped
    the run, and :class:`OutputError` when a file could not be written.
    """
    run_dir = Path(run_dir)
    refuse_taken(run_dir)
    plant = plant_of(spec)
    kind = kind_of(spec)
    with held(run_dir):
        refuse_taken(run_dir)
        if kind.runs_as_training(plant.episodic):
            return _training_as_run(spec, run_dir, plant, kind)
        spec = with_checkpoint_config(spec)
        trained = trained_before(spec)
        with _plot_worker(spec) as plots:
            ctrl = build_controller(spec, run_dir)  # a checkpoint is read before any write
            compile_s = warm_up(plant, kind, ctrl)
            env = plant.make_env(run_dir)
            try:
                obs, _ = env.reset(seed=spec.seed)   # (a port that cannot open: no writes)
                ctrl.reset(batch=1, seed=spec.seed)
                parts = _Parts(env, ctrl, kind, plant, compile_s, trained)
                return _Session(spec, run_dir, parts, LoopState(obs=np.asarray(obs)),
                                Recorder(), 0.0, plots).run()
            finally:
                env.close()


RESUME_SETTINGS = ("steps", "checkpoint_every", "progress", "log_every", "plots")
"""The run settings a resume may change: how far the run goes, how often it checkpoints,
what it shows and whether it draws; none changes a step it takes."""


@dataclass(frozen=True)
class Resumption:
    """What a resume takes from its caller (the command line); everything else is the run's
    own, from its checkpoint. ``None``: not given (the run's own)."""

    mode: str | None = None
    """The run mode asked for: must be the run's; a serial run's must be given."""
    serial_url: str | None = None
    """The port a serial run continues on (required: a resume takes no port from a file)."""
    steps: int | None = None
    """Steps of the whole run (not fewer than it has done)."""
    checkpoint_every: int | None = None
    progress: str | None = None
    log_every: int | None = None
    plots: bool | None = None


def without_paths(spec: RunSpec) -> RunSpec:
    """``spec`` without the paths and the port it was started with (the starting checkpoint,
    the caches, the serial port and record), as a checkpoint keeps it: a resume reads no path
    from a file, so what it writes stays in its folder and it opens only the port it is
    given."""
    serial = spec.serial
    if serial is not None:
        serial = dataclasses.replace(serial, url=type(serial)().url, record_path="")
    return dataclasses.replace(spec, checkpoint=None, ppo_cache_dir=None, serial=serial,
                               train=dataclasses.replace(spec.train, cache_dir=None))


def resumed_spec(saved: RunSpec, done_steps: int, run_dir: Path,
                 changes: Resumption) -> RunSpec:
    """The spec a resume of ``run_dir`` continues with: the run's own (``saved``, from its
    checkpoint, without paths: :func:`without_paths`) with ``changes``; a change that would
    change the run, or a serial run without its port, is a ``ValueError`` saying what to
    give."""
    spec = without_paths(saved)
    if changes.mode is not None and changes.mode != spec.mode:
        raise ValueError(f"mode={changes.mode} with resume={run_dir}: that is a {spec.mode} "
                         f"run, and a resume continues it as one")
    if spec.mode == "serial":
        if changes.mode != "serial" or not changes.serial_url:
            raise ValueError(f"resume={run_dir} is a serial run: give the port it continues "
                             f"on, snnctl resume={run_dir} mode=serial serial.url=PORT (a "
                             f"resume takes no port from a file)")
        spec = dataclasses.replace(spec, serial=dataclasses.replace(
            spec.serial, url=changes.serial_url))
    elif changes.serial_url is not None:
        raise ValueError(f"serial.url= with resume={run_dir}: that is a {spec.mode} run, not "
                         f"a serial one")
    given = {k: getattr(changes, k) for k in RESUME_SETTINGS
             if getattr(changes, k) is not None}
    if given.get("steps", done_steps) < done_steps:
        raise ValueError(f"steps={given['steps']} with resume={run_dir}: the run has done "
                         f"{done_steps} steps already")
    return dataclasses.replace(spec, **given)


def resume(path: str | Path, changes: Resumption | None = None) -> dict[str, Any]:
    """Continue the run whose folder (or checkpoint) is ``path``, in its folder, held for the
    life of the resume; returns the metrics.

    The checkpoint is read without running code from it (:func:`read_checkpoint`); one that
    cannot be loaded, or whose controller or env state does not fit, is a
    :class:`~snnctl.common.io.CheckpointError` raised before anything is written. The run is
    the folder's own, changed only by ``changes`` (:func:`resumed_spec`). A run whose steps
    are all done but whose outputs are missing or incomplete (they failed to write) gets its
    outputs written again from the checkpoint, without stepping (and without its port); one
    whose outputs are there has nothing to resume.
    """
    where = checkpoint_path(path)
    run_dir = where.parent
    with held(run_dir):
        ck = read_checkpoint(path)
        spec = resumed_spec(ck.spec, ck.step, run_dir, changes or Resumption())
        plant, kind = plant_of(spec), kind_of(spec)
        done = LoopOptions(steps=spec.steps, episodes=spec.episodes).reached(ck.step,
                                                                             ck.episode)
        if done and _outputs_complete(run_dir):
            raise ValueError(f"resume={str(path)!r}: that run completed all {ck.step} steps "
                             f"and its outputs are written; nothing to resume")
        ctrl = kind.restore(dataclasses.replace(spec, checkpoint=None))
        load_controller_state(ctrl, ck.controller, where)
        trained = ck.trained or {"train_env_steps": None, "train_wall_s": None}
        recorder = Recorder({k: list(v) for k, v in ck.trajectory.items()})
        episodes = np.asarray(ck.trajectory.get("episode", []), dtype=np.int64)
        state = LoopState(obs=np.asarray(ck.obs), step=ck.step, episode=ck.episode,
                          episode_step=int(np.count_nonzero(episodes == ck.episode)))
        with _plot_worker(spec) as plots:
            if done:
                parts = _Parts(None, ctrl, kind, plant, 0.0, trained)
                return _Session(spec, run_dir, parts, state, recorder, ck.wall_s,
                                plots).finish(ck.env)
            compile_s = warm_up(plant, kind, ctrl)
            env = plant.make_env(run_dir)
            try:
                env.reset(seed=spec.seed)
                try:
                    _restore_env(env, ck.env)
                except (ValueError, KeyError, TypeError) as exc:
                    raise CheckpointError(where, f"its env state does not fit this run's "
                                                 f"env: {one_line(exc)[:300]}") from None
                parts = _Parts(env, ctrl, kind, plant, compile_s, trained)
                return _Session(spec, run_dir, parts, state, recorder, ck.wall_s,
                                plots).run()
            finally:
                env.close()


def _outputs_complete(run_dir: Path) -> bool:
    """True if ``run_dir`` holds its trajectory and a ``metrics.json`` of a completed run."""
    try:
        metrics = read_metrics_json(run_dir / METRICS_FILE)
    except (OSError, ValueError):
        return False
    return metrics.get("completed") is True and (run_dir / TRAJECTORY_FILE).is_file()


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
    """The env (None: a session that only writes a finished run's outputs)."""
    ctrl: Controller
    kind: ControllerKind
    plant: Plant
    compile_s: float
    """Time the kernels took to compile (or load) before the first step, s."""
    trained: dict[str, Any]
    """What the controller was trained with before the run (:func:`trained_before`)."""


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
        self.compile_s, self.trained = parts.compile_s, parts.trained
        self.wall_before_s = float(wall_s)
        """Wall time of the run's earlier segments (a resumed run), s."""
        self.t_start = time.perf_counter()
        self.signals = Signals()
        self.stop_reason = "completed"
        """Why the steps ended (``metrics.json``'s ``stop_reason``)."""
        self.env_state: Any = None
        """The env's state a session without an env keeps (:meth:`finish`)."""
        options = LoopOptions(steps=spec.steps, episodes=spec.episodes,
                              episode_steps=spec.episode_steps)
        self.loop = ClosedLoop(env, ctrl, kind, plant, options, state)

    def run(self) -> dict[str, Any]:
        """Step to the end (or a signal), then write the outputs: the trajectory, the
        metrics and the figures first, the checkpoint that marks the run completed last."""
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
            except BaseException as exc:
                # A link fault, a full disk, a second Ctrl-C, a bug: keep everything so far.
                self.stop_reason = f"error: {one_line(exc)[:200]}"
                self._save_partial(tb)
                raise
            if not completed and self.signals.signum is not None:
                self.stop_reason = f"interrupted: {signal.Signals(self.signals.signum).name}"
            metrics = self._finish(completed, tb)
        finally:
            progress.close()
            tb.close()
        if self.signals.signum is not None and not completed:
            raise RunInterrupted(self.run_dir, loop.state.step, self.signals.signum)
        return metrics

    def finish(self, env_state: Any) -> dict[str, Any]:
        """A run whose steps are all done (its checkpoint's, with the env's state
        ``env_state``): write its outputs again."""
        self.env_state = env_state
        tb = RunLogger(self.run_dir / TB_DIR, self.spec, purge_step=self.loop.state.step,
                       controller=self.ctrl)
        try:
            return self._finish(True, tb)
        finally:
            tb.close()

    def _finish(self, completed: bool, tb: RunLogger) -> dict[str, Any]:
        """The outputs, then the checkpoint (the completed mark last: a run whose outputs
        failed to write is not marked completed, and a resume writes them)."""
        try:
            metrics = self._write_outputs(completed, tb)
        except BaseException:
            if completed:
                self._try(lambda: self.save_checkpoint(completed=False), "the checkpoint")
            raise
        self.save_checkpoint(completed=completed)
        return metrics

    # ---------------------------------------------------------------------------------
    def wall_s(self) -> float:
        """Wall time of the run's steps so far, all segments, s."""
        return self.wall_before_s + (time.perf_counter() - self.t_start)

    def save_checkpoint(self, completed: bool, path: Path | None = None) -> None:
        s = self.loop.state
        with _writing(self.run_dir):
            save_checkpoint(path or self.run_dir / CHECKPOINT_FILE, Checkpoint(
                spec=without_paths(self.spec), step=s.step, episode=s.episode,
                completed=completed, controller_name=self.spec.controller,
                controller=self.ctrl.state_dict(), obs=s.obs,
                env=_env_state(self.env) if self.env is not None else self.env_state,
                trajectory=self.rec.arrays(), config_text=self.spec.config_text,
                wall_s=self.wall_s(), trained=self.trained))

    def save_snapshot(self) -> None:
        """``snapshots/<step>/``: the checkpoint of this step and ``snapshot.json``."""
        step = self.loop.state.step
        folder = snapshot_dir(self.run_dir, step)
        wall_s = self.wall_s()
        self.save_checkpoint(completed=step >= self.spec.steps, path=folder / CHECKPOINT_FILE)
        with _writing(self.run_dir):
            write_snapshot_record(folder, controller=self.spec.controller, seed=self.spec.seed,
                                  budget=step, env_steps=step, wall_s=wall_s)

    def _try(self, write: Any, what: str) -> None:
        """``write()``, an error logged (never masking the one being raised)."""
        try:
            write()
        except Exception as exc:  # noqa: BLE001 - never mask the original error
            log.error("could not write %s: %s", what, one_line(exc))

    def _save_partial(self, tb: RunLogger) -> None:
        """Best effort after a failure: checkpoint, trajectory and metrics (completed false)."""
        self._try(lambda: self.save_checkpoint(completed=False), "the checkpoint")
        self._try(lambda: self._write_outputs(False, tb), "the run outputs")

    def _write_outputs(self, completed: bool, tb: RunLogger) -> dict[str, Any]:
        """trajectory.csv, metrics.json, TensorBoard's final scalars and (a completed run)
        the figures, drawn by the worker while the metrics are computed."""
        spec, plant = self.spec, self.plant
        traj = self.rec.arrays()
        with _writing(self.run_dir):
            write_trajectory_csv(self.run_dir / TRAJECTORY_FILE, traj, plant.columns)
            tb.save_rasters(self.run_dir / RASTERS_FILE)
        job = plant.plot_job(self.run_dir) if completed and spec.plots else None
        if job is not None and not job.needs_metrics:
            self.plots.submit(job)
        meta = {"seed": spec.seed, "controller": spec.controller, "mode": spec.mode,
                "plant_kind": spec.plant_kind, "completed": completed,
                "stop_reason": self.stop_reason, "env_steps": len(self.rec),
                "failures": int(np.sum(traj["failed"])) if len(self.rec) else 0,
                "wall_s": self.wall_s(), "compile_s": self.compile_s,
                **run_meta(self.ctrl, self.kind, self.trained)}
        link = getattr(getattr(self.env, "unwrapped", None), "link_stats", None)
        if link is not None:
            meta["link"] = link() if callable(link) else link
        try:
            metrics = plant.metrics(traj, meta)
        except ValueError as exc:
            if completed:
                raise
            metrics = {**incomplete_metrics(meta, len(self.rec), str(exc), plant.metric_keys),
                       "params": spec.metrics.to_dict()}
        with _writing(self.run_dir):
            write_metrics_json(self.run_dir / METRICS_FILE, metrics, plant.metric_keys)
        tb.log_final(metrics)
        if job is not None:
            if job.needs_metrics:
                self.plots.submit(job)
            with _writing(self.run_dir):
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
    rec = Recorder()
    t0 = time.perf_counter()
    extra = kind.train_as_run(spec, rec.keep, spec.episodes or spec.steps, run_dir)
    wall = time.perf_counter() - t0
    traj = rec.arrays()
    with _writing(run_dir):
        write_trajectory_csv(run_dir / TRAJECTORY_FILE, traj, plant.columns)
    meta = {"seed": spec.seed, "controller": spec.controller, "mode": spec.mode,
            "plant_kind": spec.plant_kind, "completed": True, "stop_reason": "completed",
            "env_steps": len(rec), "wall_s": wall, "compile_s": 0.0,
            "train_env_steps": len(rec), "train_wall_s": wall,
            "failures": int(np.sum(traj.get("failed", []))), **extra}
    metrics = plant.metrics(traj, meta)
    with _writing(run_dir):
        write_metrics_json(run_dir / METRICS_FILE, metrics, plant.metric_keys)
        if spec.plots:
            run_plot_job(plant.plot_job(run_dir))
    return metrics
