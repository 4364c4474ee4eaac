"""The experiment runner: one controller on one plate for N steps, writing a run folder.

Library code: it takes a typed :class:`RunSpec` (the CLI builds it from Hydra's config) and
a run folder, and writes there

* ``trajectory.csv`` — one row per control step (:mod:`snnctl.runs.files`),
* ``metrics.json`` — every metric of ``shared/spec/metrics.md`` with its parameters,
* ``checkpoint.pt`` — controller, plant, RNG state and the trajectory so far, atomically,
  every ``checkpoint_every`` steps and at the end (:class:`Checkpoint`: plain data only,
  loaded with ``torch.load(weights_only=True)``; loading one never runs code from the file),
* ``tb/`` — TensorBoard events, ``plots/`` — PNG figures.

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
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from snnctl.common import plaindata
from snnctl.runs.checkpoint import (
    CHECKPOINT_FILE,
    Checkpoint,
    checkpoint_path,
    read_checkpoint,
    save_checkpoint,
)
from snnctl.controllers.base import Controller
from snnctl.metrics import incomplete_metrics
from snnctl.runs.plot_worker import PlotWorker, run_plot_job
from snnctl.runs.files import (
    METRICS_FILE,
    TRAJECTORY_FILE,
    write_metrics_json,
    write_trajectory_csv,
)
from snnctl.common.io import CheckpointError, one_line, read_user_file
from snnctl.plants import SERIAL_RECORD_FILE, plant_for  # noqa: F401 (SERIAL_RECORD_FILE: the API)
from snnctl.loop.runtime import (  # noqa: F401 (re-exported: the runner's API)
    EXIT_SIGINT,
    EXIT_SIGTERM,
    Progress,
    RunInterrupted,
    Signals,
    want_bar,
)
from snnctl.spec import MODES, PROGRESS, RunSpec  # noqa: F401 (re-exported: the runner's API)

log = logging.getLogger("snnctl")
PLATE_CONTROLLERS = ("region_policy", "pd", "lqr")
"""Built-in controllers of the plate only (the others run every task)."""
# ----------------------------------------------------------------------------------------
# controllers and envs
ControllerFactory = Callable[[RunSpec, Path | None], Controller]
_CONTROLLERS: dict[str, ControllerFactory] = {}


def register_controller(name: str, factory: ControllerFactory,
                        config_type: type | None = None) -> None:
    """Make ``controller=<name>`` available; ``factory(spec, run_dir)`` builds it.

    ``config_type``: the dataclass of its ``spec.controller_config``, if it has one, so that
    checkpoints can hold it (:func:`snnctl.common.plaindata.register_dataclass`).
    """
    _CONTROLLERS[name] = factory
    if config_type is not None:
        plaindata.register_dataclass(config_type)


def make_controller(spec: RunSpec, run_dir: Path | None = None) -> Controller:
    """Build the controller ``spec.controller``: fresh weights, or those of
    ``spec.checkpoint``. A checkpoint that cannot be loaded is a :class:`CheckpointError`,
    raised before anything is written (a PPO factory writes into ``run_dir`` only once its
    model is loaded or trained)."""
    _register_builtin()
    if spec.controller not in _CONTROLLERS:
        raise ValueError(f"controller={spec.controller!r} is unknown; allowed: "
                         f"{sorted(_CONTROLLERS)}")
    kind = plant_for(spec).kind
    if kind != "plate" and spec.controller in PLATE_CONTROLLERS:
        raise ValueError(f"controller={spec.controller!r} runs on the plate only, not the "
                         f"{kind} task; for it: bdm_snn, ppo")
    saved = None
    if spec.checkpoint and spec.controller != "ppo":  # PPO's factory loads its own model
        saved = read_checkpoint(spec.checkpoint)
        saved_at = checkpoint_path(spec.checkpoint)
        if saved.controller_name != spec.controller:
            raise CheckpointError(saved_at,
                                  f"holds a {saved.controller_name!r} controller, not "
                                  f"{spec.controller!r} (controller=)")
    ctrl = _CONTROLLERS[spec.controller](spec, run_dir)
    if saved is not None:
        load_controller_state(ctrl, saved.controller, saved_at)
    return ctrl


def with_checkpoint_config(spec: RunSpec) -> RunSpec:
    """``spec`` whose BDM-SNN config is that of ``spec.checkpoint`` (the network and rule it
    was trained with), but for the run-only fields (``backend``, ``learn``) given now; the
    fields where the run's config differed are logged."""
    if not spec.checkpoint or spec.controller != "bdm_snn":
        return spec
    from snnctl.controllers.bdm_snn import checkpoint_config

    where = checkpoint_path(spec.checkpoint)
    saved = read_checkpoint(spec.checkpoint)
    if saved.controller_name != spec.controller:
        return spec                      # make_controller says what is wrong
    try:
        config, differ = checkpoint_config(saved.controller, spec.controller_config)
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(where, f"its controller config cannot be read: "
                                     f"{one_line(exc)[:300]}") from None
    if differ:
        log.info("checkpoint %s: the controller's config is the checkpoint's (this run's "
                 "differed in %s)", where, differ)
    return dataclasses.replace(spec, controller_config=config)


def load_trained(path: str | Path, controller: str = "bdm_snn",
                 **config_changes: Any) -> tuple[Controller, Checkpoint]:
    """The trained ``controller`` of a run folder (or its ``checkpoint.pt``) with its state,
    and the checkpoint; built from the run's own spec (for the BDM-SNN its checkpoint's config,
    with ``config_changes``, e.g. ``backend="reference"``). Read without running code from
    the file; anything wrong is a :class:`~snnctl.common.io.CheckpointError` naming it."""
    where = checkpoint_path(path)
    ck = read_checkpoint(path)
    if ck.controller_name != controller:
        what = "a BDM-SNN (controller=bdm_snn)" if controller == "bdm_snn" else repr(controller)
        raise CheckpointError(where, f"holds a {ck.controller_name!r} controller, not {what}")
    spec = dataclasses.replace(ck.spec, checkpoint=None)
    if controller == "bdm_snn":
        from snnctl.controllers.bdm_snn import checkpoint_config
        try:
            config, _ = checkpoint_config(ck.controller, spec.controller_config)
            config = config.replace(**config_changes)
        except (AttributeError, KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(where, f"its bdm_snn config is not usable: "
                                         f"{one_line(exc)[:300]}") from None
        spec = dataclasses.replace(spec, controller_config=config)
    try:
        ctrl = make_controller(spec)
    except ValueError as exc:
        raise CheckpointError(where, f"its controller cannot be built: {one_line(exc)[:300]}"
                              ) from None
    load_controller_state(ctrl, ck.controller, where)
    return ctrl, ck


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


_BUILTIN_REGISTERED: list[bool] = []


def _register_builtin() -> None:
    if _BUILTIN_REGISTERED:
        return
    _BUILTIN_REGISTERED.append(True)
    from snnctl.controllers.base import RegionPolicyController

    register_controller("region_policy",
                        lambda spec, run_dir: RegionPolicyController(spec.plant, spec.task))

    def snn(spec: RunSpec, run_dir):
        from snnctl.controllers.bdm_snn import BDMSNNController
        return BDMSNNController(spec.plant, spec.task, spec.controller_config, seed=spec.seed)

    def pd(spec: RunSpec, run_dir):
        from snnctl.baselines.classical import PDController
        return PDController(spec.plant, spec.task, spec.controller_config)

    def lqr(spec: RunSpec, run_dir):
        from snnctl.baselines.classical import LQRController
        return LQRController(spec.plant, spec.task, spec.controller_config)

    def ppo(spec: RunSpec, run_dir):
        from snnctl.baselines.ppo import PPOController
        if spec.checkpoint:
            return PPOController.load(_ppo_model_path(spec.checkpoint), config=spec.ppo,
                                      plant=spec.plant, decision=spec.task)
        return _trained_ppo(spec, run_dir)

    register_controller("bdm_snn", snn)
    register_controller("pd", pd)
    register_controller("lqr", lqr)
    register_controller("ppo", ppo)


PPO_MODEL_FILE = "ppo_model.zip"
"""Name of the trained PPO model in a run folder."""


def ppo_cache_path(spec: RunSpec) -> Path | None:
    """Where the PPO model trained for ``spec``'s (plant, task, ppo config) is cached (None:
    no ``ppo_cache_dir``)."""
    import hashlib

    if not spec.ppo_cache_dir:
        return None
    key = hashlib.sha256(repr((spec.plant, spec.task, spec.ppo)).encode()).hexdigest()[:16]
    return Path(spec.ppo_cache_dir) / f"ppo_{key}.zip"


def _trained_ppo(spec: RunSpec, run_dir: Path | None):
    """Train PPO on the run's plant (or take the cached model of the same settings).

    A cached model is loaded like any model a user hands in (:meth:`PPOController.load`: the
    policy weights and snnctl's JSON record only; nothing in it is unpickled) before its
    bytes are copied into the run folder.
    """
    from snnctl.baselines.ppo import PPOController, train_ppo

    from snnctl.common.io import atomic_write_bytes
    from snnctl.experiments.training import cache_lock

    if run_dir is None:
        raise ValueError("training PPO needs a run folder")
    cache = ppo_cache_path(spec)
    with cache_lock(cache):  # parallel jobs of a sweep: one trains, the others wait for it
        if cache is not None and cache.is_file():
            data = read_user_file(cache)
            ctrl = PPOController.from_model_data(data, cache, config=spec.ppo,
                                                 plant=spec.plant, decision=spec.task)
            atomic_write_bytes(Path(run_dir) / PPO_MODEL_FILE, data)
            log.info("PPO: reusing the trained model %s", cache)
            return ctrl
        ctrl = train_ppo(spec.plant, spec.task, spec.ppo, run_dir,
                         progress_bar=want_bar(spec.progress))
        if cache is not None:
            atomic_write_bytes(cache, (run_dir / PPO_MODEL_FILE).read_bytes())
    return ctrl


def _ppo_model_path(path: str) -> Path:
    p = Path(path)
    if p.is_dir() and not (p / PPO_MODEL_FILE).is_file():
        raise CheckpointError(p, f"no {PPO_MODEL_FILE} in this folder (controller=ppo starts "
                                 f"from a PPO run's folder or model file)")
    return p / PPO_MODEL_FILE if p.is_dir() else p


def make_env(spec: RunSpec, run_dir: Path | None = None):
    """The env of the run (its plant's: :func:`snnctl.plants.plant_for`)."""
    return plant_for(spec).make_env(spec, run_dir)


# ----------------------------------------------------------------------------------------
# the loop
@dataclass
class _Recorder:
    """Trajectory columns, appended step by step (lists of python scalars)."""

    columns: dict[str, list] = field(default_factory=dict)

    def add(self, row: dict[str, Any]) -> None:
        if not self.columns:
            self.columns = {k: [] for k in row}
        for k, v in row.items():
            self.columns[k].append(v)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v) for k, v in self.columns.items()}

    def __len__(self) -> int:
        return len(self.columns.get("step", ()))


def run(spec: RunSpec, run_dir: Path) -> dict[str, Any]:
    """Run ``spec`` into the (new) folder ``run_dir``; returns the metrics.

    Raises ``ValueError`` if ``run_dir`` already holds another run's outputs, and
    :class:`RunInterrupted` after saving everything when a signal stopped the run.
    """
    run_dir = Path(run_dir)
    for name in (METRICS_FILE, CHECKPOINT_FILE, TRAJECTORY_FILE):
        if (run_dir / name).exists():
            raise ValueError(f"run folder {run_dir} already holds a run ({name}); a run never "
                             f"overwrites another's folder: choose a new hydra.run.dir, or "
                             f"resume={run_dir}")
    if spec.controller == "ppo" and plant_for(spec).kind == "cartpole":
        return _ppo_training_run(spec, run_dir)
    from snnctl.experiments.training import with_training

    spec = with_training(spec, run_dir)    # a training phase: the checkpoint it trained
    spec = with_checkpoint_config(spec)
    plots = _plot_worker(spec)
    try:
        ctrl = make_controller(spec, run_dir)  # loads spec.checkpoint before anything is written
        run_dir.mkdir(parents=True, exist_ok=True)
        env = make_env(spec, run_dir)
        try:
            obs, _ = env.reset(seed=spec.seed)
            ctrl.reset(batch=1, seed=spec.seed)
            loop = _Loop(spec, run_dir, env, ctrl, obs=obs, start_step=0, episode=0,
                         recorder=_Recorder(), plots=plots)
            return loop.run()
        finally:
            env.close()
    finally:
        if plots is not None:
            plots.close()


def _plot_worker(spec: RunSpec) -> PlotWorker | None:
    """The run's plot worker, started before the controller and env are built (so that it has
    imported the plotting stack by the end of a short run); None without ``spec.plots``. A
    real plate's (``mode="serial"``) starts no process: nothing competes with its real-time
    loop, and its figures are drawn in process once the plate is done."""
    return PlotWorker(start=spec.mode != "serial") if spec.plots else None


def _ppo_training_run(spec: RunSpec, run_dir: Path) -> dict[str, Any]:
    """PPO on an episodic task (CartPole): the run is PPO's training (it learns from its
    training episodes, as the SNN learns online); every training step of its ``n_envs`` envs
    is a trajectory row, the metrics are the plant's, the model goes to the run folder. Such
    a run has no checkpoint: it is not resumed but run again."""
    from snnctl.baselines.ppo import MODEL_FILENAME, save_model
    from snnctl.baselines.ppo_cartpole import train_on_cartpole

    if spec.ppo is None:
        raise ValueError("controller=ppo needs its ppo config")
    if spec.checkpoint:
        raise ValueError("checkpoint= with controller=ppo on CartPole: a PPO CartPole run is "
                         "its training; there is nothing to start from")
    plant = plant_for(spec)
    run_dir.mkdir(parents=True, exist_ok=True)
    rec = _Recorder()
    t0 = time.perf_counter()
    model, episodes = train_on_cartpole(spec.task, spec.ppo, spec.seed, rec.add,
                                        spec.episodes or spec.steps)
    wall = time.perf_counter() - t0
    save_model(model, run_dir / MODEL_FILENAME, spec.ppo)
    traj = rec.arrays()
    write_trajectory_csv(run_dir / TRAJECTORY_FILE, traj, plant.columns)
    meta = {"seed": spec.seed, "controller": spec.controller, "mode": spec.mode,
            "completed": True, "env_steps": len(rec), "training_wall_s": wall,
            "failures": int(np.sum(traj.get("failed", []))), "n_envs": spec.ppo.n_envs}
    metrics = plant.metrics(traj, spec, meta)
    write_metrics_json(run_dir / METRICS_FILE, metrics, plant.metric_keys)
    if spec.plots:
        job = plant.plot_job(run_dir, spec)
        run_plot_job(job.function, job.kwargs)
    return metrics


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
    ctrl = _controller_to_restore(spec, run_dir)
    load_controller_state(ctrl, ck.controller, where)
    plots = _plot_worker(spec)
    try:
        env = make_env(spec, run_dir)
        try:
            env.reset(seed=spec.seed)
            try:
                _restore_env(env, ck.env)
            except (ValueError, KeyError, TypeError) as exc:
                raise CheckpointError(where, f"its env state does not fit this run's env: "
                                             f"{one_line(exc)[:300]}") from None
            recorder = _Recorder(columns={k: list(v) for k, v in ck.trajectory.items()})
            loop = _Loop(spec, run_dir, env, ctrl, obs=ck.obs, start_step=ck.step,
                         episode=ck.episode, recorder=recorder, wall_s=ck.wall_s, plots=plots)
            return loop.run()
        finally:
            env.close()
    finally:
        if plots is not None:
            plots.close()


def _controller_to_restore(spec: RunSpec, run_dir: Path) -> Controller:
    """The controller a resumed run loads its checkpointed state into: built from the spec
    (PPO: the architecture of ``spec.ppo``; its weights come from the checkpoint)."""
    if spec.controller == "ppo":
        from snnctl.baselines.ppo import PPOController

        if spec.ppo is None:
            raise ValueError("resuming a PPO run needs its spec.ppo config")
        return PPOController.from_config(spec.ppo, plant=spec.plant, decision=spec.task)
    return make_controller(dataclasses.replace(spec, checkpoint=None), run_dir)


def _stateful(env) -> Any:
    """The env (or, inside wrappers, the innermost env) that has ``get_state`` (None: none)."""
    for candidate in (env, env.unwrapped):
        if hasattr(candidate, "get_state") and hasattr(candidate, "set_state"):
            return candidate
    return None


def _env_state(env) -> Any:
    """The env's state as plain data (None: an env without one, e.g. a real plate)."""
    holder = _stateful(env)
    return None if holder is None else holder.get_state()


def _restore_env(env, state: Any) -> None:
    holder = _stateful(env)
    if holder is not None:
        holder.set_state(state)
    elif state is not None:
        raise ValueError(f"{type(env.unwrapped).__name__} has no state to restore")


class _Loop:
    def __init__(self, spec: RunSpec, run_dir: Path, env, ctrl: Controller, *, obs, start_step,
                 episode, recorder: _Recorder, wall_s: float = 0.0,
                 plots: PlotWorker | None = None):
        self.spec, self.run_dir, self.env, self.ctrl = spec, run_dir, env, ctrl
        self.plots = plots
        """The worker that draws the figures of a completed run (None: no figures)."""
        self.wall_before_s = float(wall_s)
        """Wall time of the run's earlier segments (a resumed run), s."""
        self.t_start = time.perf_counter()
        self.obs = np.asarray(obs)
        self.step = int(start_step)
        self.episode = int(episode)
        self.rec = recorder
        # Steps of the current episode so far (a resumed run counts them from its trajectory).
        self.episode_step = int(np.count_nonzero(
            np.asarray(recorder.columns.get("episode", []), dtype=np.int64) == self.episode))
        self.plant = plant_for(spec)

    # ---------------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        from snnctl.runs.tensorboard import RunLogger

        spec = self.spec
        signals = Signals()
        tb = RunLogger(self.run_dir / "tb", spec, purge_step=self.step, controller=self.ctrl)
        bar = Progress(spec, self.step)
        snapshots = set(spec.snapshot_steps)
        self.t_start = time.perf_counter()
        try:
            try:
                with signals.installed():
                    while not self._done():
                        row = self._one_step()
                        self.rec.add(row)
                        self.step += 1
                        summary = self.plant.summary(row)
                        tb.log_step(self.step, row, summary, self.ctrl)
                        bar.update(self.step, summary)
                        if self.step in snapshots:
                            self._save_snapshot()
                        if spec.checkpoint_every and self.step % spec.checkpoint_every == 0 \
                                and self.step < spec.steps:
                            self._save_checkpoint(completed=False)
                        if signals.signum is not None:
                            break
            except BaseException:
                # A link fault, a second Ctrl-C, a bug: keep everything recorded so far.
                self._save_partial(tb)
                raise
            completed = self._done()
            self._save_checkpoint(completed=completed)
            metrics = self._write_outputs(completed, tb)
        finally:
            bar.close()
            tb.close()
        if signals.signum is not None and not completed:
            raise RunInterrupted(self.run_dir, self.step, signals.signum)
        return metrics

    def _done(self) -> bool:
        """All ``spec.steps`` steps are done, or all ``spec.episodes`` episodes."""
        return self.step >= self.spec.steps or 0 < self.spec.episodes <= self.episode

    def _one_step(self) -> dict[str, Any]:
        env, ctrl, obs, plant = self.env, self.ctrl, self.obs, self.plant
        t0 = time.perf_counter()
        action = np.asarray(ctrl.predict(obs[None]))[0]
        t1 = time.perf_counter()
        obs2, reward, terminated, truncated, info = env.step(plant.env_action(action))
        t2 = time.perf_counter()
        ctrl.observe(plant.controller_rewards(reward, info), info, np.array([terminated]))
        t3 = time.perf_counter()
        row = plant.row(self.step, obs, action, obs2, reward, info, terminated, truncated)
        row.update(decision_us=((t1 - t0) + (t3 - t2)) * 1e6, episode=self.episode,
                   failed=bool(terminated))
        self.episode_step += 1
        if (terminated or truncated
                or 0 < self.spec.episode_steps <= self.episode_step):
            self.episode += 1
            self.episode_step = 0
            obs2, _ = env.reset()
            ctrl.reset(batch=1)
        self.obs = np.asarray(obs2)
        return row

    # ---------------------------------------------------------------------------------
    def _save_partial(self, tb) -> None:
        """Best effort after a failure: checkpoint, trajectory and metrics (completed false)."""
        try:
            self._save_checkpoint(completed=False)
        except Exception as exc:  # noqa: BLE001 - never mask the original error
            log.error("could not write the checkpoint: %s", exc)
        try:
            self._write_outputs(False, tb)
        except Exception as exc:  # noqa: BLE001 - never mask the original error
            log.error("could not write the run outputs: %s", exc)

    def wall_s(self) -> float:
        """Wall time of the run's steps so far, all segments, s."""
        return self.wall_before_s + (time.perf_counter() - self.t_start)

    def _save_checkpoint(self, completed: bool, path: Path | None = None) -> None:
        save_checkpoint(path or self.run_dir / CHECKPOINT_FILE, Checkpoint(
            spec=self.spec, step=self.step, episode=self.episode, completed=completed,
            controller_name=self.spec.controller, controller=self.ctrl.state_dict(),
            env=_env_state(self.env), obs=self.obs, trajectory=self.rec.arrays(),
            config_text=self.spec.config_text, wall_s=self.wall_s()))

    def _save_snapshot(self) -> None:
        """``snapshots/<step>/``: the checkpoint of this step and ``snapshot.json``."""
        from snnctl.experiments.training import snapshot_dir, write_snapshot_record

        folder = snapshot_dir(self.run_dir, self.step)
        wall_s = self.wall_s()
        self._save_checkpoint(completed=self.step >= self.spec.steps,
                              path=folder / CHECKPOINT_FILE)
        write_snapshot_record(folder, controller=self.spec.controller, seed=self.spec.seed,
                              budget=self.step, env_steps=self.step, wall_s=wall_s)

    def _write_outputs(self, completed: bool, tb) -> dict[str, Any]:
        """trajectory.csv, metrics.json, TensorBoard's final scalars and (a completed run
        with a plot worker) the figures, drawn by the worker while the metrics are
        computed."""
        spec = self.spec
        traj = self.rec.arrays()
        write_trajectory_csv(self.run_dir / TRAJECTORY_FILE, traj, self.plant.columns)
        worker = self.plots if completed else None
        job = self.plant.plot_job(self.run_dir, spec) if worker is not None else None
        if worker is not None and job is not None and not job.needs_metrics:
            worker.submit(job)
        from snnctl.experiments.training import run_meta

        meta = {"seed": spec.seed, "controller": spec.controller, "mode": spec.mode,
                "completed": completed, "env_steps": len(self.rec),
                "failures": int(np.sum(traj["failed"])) if len(self.rec) else 0,
                "wall_s": self.wall_s(), **run_meta(spec, self.ctrl)}
        backend = getattr(self.ctrl, "backend", None)
        if isinstance(backend, str):
            meta["backend"] = backend
        link = getattr(self.env.unwrapped, "link_stats", None)
        if link is not None:
            meta["link"] = link() if callable(link) else link
        try:
            metrics = self.plant.metrics(traj, spec, meta)
        except ValueError as exc:
            if completed:
                raise
            metrics = {**incomplete_metrics(meta, len(self.rec), str(exc)),
                       "params": spec.metrics.to_dict()}
        write_metrics_json(self.run_dir / METRICS_FILE, metrics, self.plant.metric_keys)
        tb.log_final(metrics)
        if worker is not None and job is not None:
            if job.needs_metrics:
                worker.submit(job)
            worker.wait()
        return metrics


