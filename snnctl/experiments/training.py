"""Training before scoring: trained controllers and their snapshots, kept in a cache.

A *training* runs one learning controller from fresh weights on the run's plate for the
largest of its *budgets* (environment steps, summed over all training plates) and keeps a
*snapshot* of the controller at each budget. The BDM-SNN (or any controller the runner
drives) trains through the runner itself (:func:`snnctl.runs.session.run` with the recipe of
``+experiment=train_robust``: ``episode_steps``-step episodes from random starts, learning
on); its snapshot at budget b is the checkpoint the training run wrote after step b, i.e. the
controller a run of b steps ends with, bit for bit. PPO trains with stable-baselines3
(:func:`snnctl.baselines.ppo.train_ppo`); its snapshot at budget b is the model after the first
update at or past b env steps, i.e. the model ``ppo.total_timesteps=b`` trains (SB3
completes its last rollout, so a snapshot states the env steps it actually took).

A training lives in an *entry* folder: in ``cache_dir`` under a hash of everything that
decides its outcome — for the runner's controllers (controller, plant, task, controller
config with learning on, episode length, seed, budgets), for PPO (plant, task, PPO config,
budgets) — or, without a cache, in the folder of the run that needed it. Entries are reused
across runs and sweeps; parallel jobs needing the same entry take a lock
(:func:`cache_lock`), so one trains and the others wait and reuse it. An interrupted
training of the runner's controllers is resumed from its checkpoint by the next run that
needs it; an interrupted PPO training starts again.

The entry holds ``training.json`` (:data:`TRAINING_RECORD`: what was trained and how long
it took; written last, so a training that failed or was interrupted has none) and
``snapshots/<budget>/`` each with the controller (``checkpoint.pt``, or ``ppo_model.zip``
for PPO: load either with ``checkpoint=<that folder>``) and ``snapshot.json``
(:data:`SNAPSHOT_RECORD`: budget, env steps trained, training wall time up to it).

:func:`with_training` is the runner's hook for a run's training phase (``train.steps``,
:class:`~snnctl.spec.TrainingSpec`); :func:`run_meta` states in a run's ``metrics.json``
the training its controller had (``train_env_steps``, ``train_wall_s``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from snnctl.common.io import CheckpointError, atomic_write_json
from snnctl.common.locks import cache_lock
from snnctl.controllers.base import CONTROLLERS, ControllerKind
from snnctl.runfiles import Snapshot, read_snapshot, snapshot_dir
from snnctl.runs import session
from snnctl.runs.checkpoint import CHECKPOINT_FILE, read_checkpoint
from snnctl.spec import RunSpec, TrainingSpec

log = logging.getLogger("snnctl")

TRAINING_RECORD = "training.json"
"""A finished training's record in its entry folder (written last)."""
TRAIN_DIR = "train"
"""Entry folder of a run's training phase inside the run's folder when there is no cache."""
KEY_VERSION = 1
"""Part of every cache key: raised when what a key stands for changes."""
KEY_HEX_CHARS = 16
"""Hex digits of the SHA-256 of the key material in an entry's name."""
TRAIN_CHECKPOINT_EVERY = 50_000
"""Steps between the periodic checkpoints of a training run (resume points; each holds the
trajectory so far, so they are sparse)."""
TRAIN_TB_SCALAR_EVERY = 100
"""Steps between TensorBoard scalars of a training run."""
TRAIN_LOG_EVERY = 10_000
"""Steps between progress lines of a training run."""


@dataclass(frozen=True)
class Training:
    """A finished training: its entry folder and its snapshots (by budget)."""

    entry: Path
    snapshots: tuple[Snapshot, ...]
    reused: bool
    """Found finished in the cache (not trained by this call)."""

    @property
    def final(self) -> Snapshot:
        return self.snapshots[-1]

    def snapshot(self, budget: int) -> Snapshot:
        for s in self.snapshots:
            if s.budget == budget:
                return s
        raise KeyError(f"no snapshot at budget {budget}; budgets: "
                       f"{[s.budget for s in self.snapshots]}")


class TrainingInterrupted(RuntimeError):
    """A signal stopped a training; what it did so far is saved in its entry."""

    def __init__(self, entry: Path, step: int, signum: int, exit_code: int):
        self.entry, self.step, self.signum, self._exit_code = entry, step, signum, exit_code
        super().__init__(f"interrupted at step {step} of training (saved in {entry}); run the "
                         f"same command again to continue the training")

    @property
    def exit_code(self) -> int:
        return self._exit_code


# ----------------------------------------------------------------------------------------
# records
def read_training(entry: Path, budgets: Sequence[int]) -> Training | None:
    """The finished training in ``entry`` with a snapshot at every one of ``budgets`` (None:
    not finished, or a snapshot is missing)."""
    entry = Path(entry)
    if not (entry / TRAINING_RECORD).is_file():
        return None
    snaps, missing = _read_snapshots(entry, budgets)
    if missing:
        return None
    return Training(entry=entry, snapshots=snaps, reused=True)


def _read_snapshots(entry: Path, budgets: Sequence[int]
                    ) -> tuple[tuple[Snapshot, ...], list[int]]:
    """The snapshots of ``entry`` that are there (in ``budgets``' order), and the budgets
    that have none."""
    found: list[Snapshot] = []
    missing: list[int] = []
    for b in budgets:
        snap = read_snapshot(snapshot_dir(entry, b))
        if snap is None:
            missing.append(b)
        else:
            found.append(snap)
    return tuple(found), missing


def _write_training(entry: Path, snaps: Sequence[Snapshot], material: str) -> None:
    final = snaps[-1]
    atomic_write_json(entry / TRAINING_RECORD, {
        "controller": final.controller, "seed": final.seed,
        "budgets": [s.budget for s in snaps], "env_steps": final.env_steps,
        "wall_s": final.wall_s,
        "env_steps_per_s": final.env_steps / final.wall_s if final.wall_s > 0 else None,
        "snapshots": [s.record() for s in snaps], "key": material})


# ----------------------------------------------------------------------------------------
# the cache
def entry_key(material: str) -> str:
    """The hex digest naming a cache entry of the key material ``material``."""
    return hashlib.sha256(material.encode()).hexdigest()[:KEY_HEX_CHARS]


def _budgets(budgets: Sequence[int]) -> tuple[int, ...]:
    b = tuple(budgets)
    if not b or any(not isinstance(v, int) or isinstance(v, bool) or v < 1 for v in b) \
            or list(b) != sorted(set(b)):
        raise ValueError(f"budgets={list(b)!r} must be increasing env-step counts >= 1")
    return b


def train(spec: RunSpec, budgets: Sequence[int], *, seed: int, episode_steps: int,
          cache_dir: str | None, work_dir: Path) -> Training:
    """Train ``spec``'s controller (on ``spec.plant`` with ``spec.task``) from fresh weights
    with ``seed`` up to the largest of ``budgets``, a snapshot at each; or find that training
    finished in ``cache_dir``. Without a cache the entry is ``work_dir/train``.

    Raises ``ValueError`` for a controller without anything to learn,
    :class:`TrainingInterrupted` when a signal stopped the training (its state is saved),
    and whatever the training raised when it failed (nothing is recorded as trained).
    """
    budgets = _budgets(budgets)
    kind = CONTROLLERS.get(spec.controller)
    if not kind.learns:
        learners = [n for n in CONTROLLERS if CONTROLLERS.get(n).learns]
        raise ValueError(f"controller={spec.controller!r} does not learn; only learning "
                         f"controllers ({', '.join(learners)}) are trained")
    if kind.own_trainer:
        return _train_own(spec, kind, budgets, seed=seed, cache_dir=cache_dir,
                          work_dir=work_dir)
    return _train_in_loop(spec, kind, budgets, seed=seed, episode_steps=episode_steps,
                          cache_dir=cache_dir, work_dir=work_dir)


def _entry(cache_dir: str | None, prefix: str, material: str, work_dir: Path
           ) -> tuple[Path, Path | None]:
    """(entry folder, the path to lock: None without a cache)."""
    if not cache_dir:
        return Path(work_dir) / TRAIN_DIR, None
    entry = Path(cache_dir) / f"{prefix}_{entry_key(material)}"
    return entry, entry


def _clear(entry: Path) -> None:
    """Empty an entry that holds no usable training (a crash before its first checkpoint)."""
    if entry.exists():
        shutil.rmtree(entry)


def _training_spec(spec: RunSpec, kind: ControllerKind, budgets: tuple[int, ...], seed: int,
                   episode_steps: int) -> RunSpec:
    config = kind.learning_config(spec.controller_config, True)
    steps = budgets[-1]
    try:
        return RunSpec(
            mode="sim", seed=seed, steps=steps, episode_steps=episode_steps,
            plant_kind=spec.plant_kind, plant=spec.plant, task=spec.task,
            controller=spec.controller, controller_config=config,
            metrics=spec.metrics, checkpoint_every=TRAIN_CHECKPOINT_EVERY, tb_every=0,
            tb_scalar_every=TRAIN_TB_SCALAR_EVERY, log_every=TRAIN_LOG_EVERY,
            progress=spec.progress, plots=False, snapshot_steps=budgets,
            config_text=f"# training of {spec.controller}: {steps} steps in {episode_steps}-"
                        f"step episodes, seed {seed}, snapshots at {list(budgets)}")
    except ValueError as exc:
        raise ValueError(f"training of {steps} steps: {exc}") from None


def _train_in_loop(spec: RunSpec, kind: ControllerKind, budgets: tuple[int, ...], *,
                   seed: int, episode_steps: int, cache_dir: str | None, work_dir: Path
                   ) -> Training:
    """A learner of the closed loop: a run of ``budgets[-1]`` steps (``episode_steps``-step
    episodes, learning on) with a snapshot at each budget."""
    tspec = _training_spec(spec, kind, budgets, seed, episode_steps)
    material = repr((KEY_VERSION, tspec.controller, tspec.plant, tspec.task,
                     tspec.controller_config, episode_steps, seed, budgets))
    entry, lock = _entry(cache_dir, tspec.controller, material, work_dir)
    with cache_lock(lock):
        done = read_training(entry, budgets)
        if done is not None:
            log.info("training: reusing %s", entry)
            return done
        resumable = False
        if (entry / CHECKPOINT_FILE).is_file():
            try:
                ck = read_checkpoint(entry)
                resumable = repr(ck.spec.controller_config) == repr(tspec.controller_config) \
                    and ck.spec.snapshot_steps == budgets and ck.spec.seed == seed
                resumable = resumable and not ck.completed
            except CheckpointError as exc:
                log.warning("training: %s; training again", exc)
        try:
            if resumable:
                log.info("training: resuming the interrupted training in %s", entry)
                session.resume(entry)
            elif not (entry / CHECKPOINT_FILE).is_file() or not _completed(entry):
                _clear(entry)
                log.info("training %s for %d steps (seed %d) into %s", tspec.controller,
                         budgets[-1], seed, entry)
                session.run(tspec, entry)
        except session.RunInterrupted as exc:
            raise TrainingInterrupted(entry, exc.step, exc.signum, exc.exit_code) from None
        return _finished(entry, budgets, material, "training")


def _finished(entry: Path, budgets: tuple[int, ...], material: str, what: str) -> Training:
    """The record of a training that just ran in ``entry``: its snapshots at ``budgets``
    (every one must exist), written to the entry's training record."""
    snaps, missing = _read_snapshots(entry, budgets)
    if missing:
        raise ValueError(f"{what} in {entry} finished without the snapshots at {missing} env "
                         f"steps")
    _write_training(entry, snaps, material)
    return Training(entry=entry, snapshots=snaps, reused=False)


def _completed(entry: Path) -> bool:
    try:
        return read_checkpoint(entry).completed
    except ValueError:
        return False


def _train_own(spec: RunSpec, kind: ControllerKind, budgets: tuple[int, ...], *, seed: int,
               cache_dir: str | None, work_dir: Path) -> Training:
    """A learner with a trainer of its own (PPO: stable-baselines3's)."""
    material = repr((KEY_VERSION, *kind.training_key(spec, seed, budgets)))
    entry, lock = _entry(cache_dir, kind.name, material, work_dir)
    with cache_lock(lock):
        done = read_training(entry, budgets)
        if done is not None:
            log.info("training: reusing %s", entry)
            return done
        _clear(entry)
        log.info("training %s for %d env steps (seed %d) into %s", kind.name, budgets[-1],
                 seed, entry)
        kind.train(spec, seed, budgets, entry)
        return _finished(entry, budgets, material, f"{kind.name} training")


# ----------------------------------------------------------------------------------------
# the runner's hooks
def with_training(spec: RunSpec, run_dir: Path) -> RunSpec:
    """``spec`` whose controller starts from the one its training phase (``spec.train``)
    trained: the phase's snapshot as ``checkpoint``. Unchanged without a phase."""
    phase: TrainingSpec = spec.train
    if phase.steps == 0:
        return spec
    if spec.checkpoint:
        raise ValueError(f"train.steps={phase.steps} trains from fresh weights; it cannot "
                         f"start from checkpoint={spec.checkpoint!r} (leave one of them out)")
    done = train(spec, (phase.steps,), seed=phase.seed, episode_steps=phase.episode_steps,
                 cache_dir=phase.cache_dir, work_dir=run_dir)
    return dataclasses.replace(spec, checkpoint=str(done.final.path))


def run_with_training(spec: RunSpec, run_dir: Path) -> dict[str, Any]:
    """A run with its training phase (``spec.train``; none: just the run): the phase trains
    (or finds its controller in the cache), then the run's scored steps start from it; the
    run folder is held for both (:func:`snnctl.runs.session.held`)."""
    if spec.train.steps == 0:
        return session.run(spec, run_dir)
    session.refuse_taken(Path(run_dir))
    with session.held(Path(run_dir)):
        return session.run(with_training(spec, run_dir), run_dir)
