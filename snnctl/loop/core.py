"""The closed loop: observe -> decide -> act -> learn -> record, one step at a time.

Every run of a controller on a plant goes through :class:`ClosedLoop`: a plain run, a
training, the evaluations of a learning curve or of the comparison, sim-to-real and a real
plate over the serial line. What differs between them are the loop's options and callbacks,
never a copy of the loop:

* **options** (:class:`LoopOptions`): how long (steps, episodes), where episodes end
  (``episode_steps``), and whether the controller learns (``learn``: None leaves it as it
  was built);
* **callbacks** (:class:`Callback`): they observe each step's row (recording the trajectory,
  checkpointing, progress, TensorBoard, the sim-to-real firing rates) and may ask the loop to
  stop; only the loop steps the env and the controller (and so their random streams), so a
  callback never changes a trajectory.

One step (row ``k``): the controller acts on the observation (its ``predict``), the env steps,
the controller observes the outcome (its ``observe``: learning happens there), and the row is
the plant's columns, the controller's record (its kind's :meth:`~snnctl.controllers.base.
ControllerKind.record`), ``decision_us`` (the controller's time in ``predict`` and
``observe``, µs), ``episode`` and ``failed``. When an episode ends (terminated, truncated, or
``episode_steps`` reached) the env and the controller start the next one; the learned weights
are kept.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from snnctl.controllers.base import Controller, ControllerKind
from snnctl.plants.base import Plant

US_PER_S = 1e6
"""Microseconds per second (``decision_us``)."""
STOP_COMPLETED, STOP_INTERRUPTED, STOP_ERROR = "completed", "interrupted", "error"
"""Why the loop stopped stepping (:meth:`~snnctl.plants.base.Plant.halt`'s ``reason``): every
step done, a callback asked it to stop (a signal), or an exception."""


@dataclass(frozen=True)
class LoopOptions:
    """How long the loop runs and what the controller does on the way."""

    steps: int
    """Stop after this many steps in all (a resumed loop counts its earlier ones)."""
    episodes: int = 0
    """Stop after this many episodes (0: after ``steps`` only)."""
    episode_steps: int = 0
    """End an episode after this many steps, the plant restarting from a new start and the
    learner keeping its weights (0: episodes end only when the env ends them)."""
    learn: bool | None = None
    """Switch the controller's online learning on or off at the start (None: leave it)."""

    def __post_init__(self) -> None:
        for name, low in (("steps", 1), ("episodes", 0), ("episode_steps", 0)):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < low:
                raise ValueError(f"{name}={v!r} must be an integer >= {low}")

    def reached(self, step: int, episode: int) -> bool:
        """Every step, or every episode, asked for is done at ``step`` steps done and the
        next step in ``episode``."""
        return step >= self.steps or 0 < self.episodes <= episode


@dataclass
class LoopState:
    """Where a loop is: what a checkpoint keeps to continue it exactly."""

    obs: np.ndarray
    """The observation the next step acts on."""
    step: int = 0
    """Steps done."""
    episode: int = 0
    """The episode the next step belongs to."""
    episode_step: int = 0
    """Steps of that episode done."""


class Callback:
    """Observes the loop (every method a no-op here)."""

    def on_start(self, loop: ClosedLoop) -> None:
        """Before the first step of :meth:`ClosedLoop.run`."""

    def on_step(self, loop: ClosedLoop, row: Mapping[str, Any]) -> None:
        """After each step, with its row (``loop.state`` is already past it)."""

    def on_end(self, loop: ClosedLoop, completed: bool) -> None:
        """After the last step (``completed``: every step or episode asked for is done)."""

    def should_stop(self) -> bool:
        """Ask the loop to stop after this step."""
        return False


class ClosedLoop:
    """One controller on one env of a plant (module docstring).

    Args:
        env: the plant's env (Gymnasium API: ``reset``, ``step``).
        controller: the controller, and ``kind``, its kind.
        plant: the run's plant (its rows, its env actions and rewards).
        options: :class:`LoopOptions`.
        state: where to start (:meth:`start` makes the first one).
        callbacks: observers of the steps.
    """

    def __init__(self, env: Any, controller: Controller, kind: ControllerKind, plant: Plant,
                 options: LoopOptions, state: LoopState,
                 callbacks: Sequence[Callback] = ()):
        self.env, self.controller, self.kind, self.plant = env, controller, kind, plant
        self.options = options
        self.state = state
        self.callbacks = list(callbacks)

    @classmethod
    def start(cls, env: Any, controller: Controller, kind: ControllerKind, plant: Plant,
              options: LoopOptions, seed: int | None,
              callbacks: Sequence[Callback] = ()) -> ClosedLoop:
        """A loop at its first step: the env reset with ``seed``, the controller reset for one
        plate (re-seeded with ``seed``: a trained controller keeps its weights)."""
        obs, _ = env.reset(seed=seed)
        controller.reset(batch=1, seed=seed)
        return cls(env, controller, kind, plant, options, LoopState(obs=np.asarray(obs)),
                   callbacks)

    def done(self) -> bool:
        """Every step, or every episode, asked for is done."""
        return self.options.reached(self.state.step, self.state.episode)

    def run(self) -> bool:
        """Step until done or a callback asks to stop; returns whether it is done. However
        the stepping ends (done, a stop, an error, a second Ctrl-C), the plant is made safe
        first (:meth:`~snnctl.plants.base.Plant.halt`: a real plate levelled), before any
        callback's end or output."""
        if self.options.learn is not None:
            self.kind.set_learning(self.controller, self.options.learn)
        for cb in self.callbacks:
            cb.on_start(self)
        stop = False
        reason = STOP_ERROR
        try:
            while not stop and not self.done():
                row = self.step()
                for cb in self.callbacks:
                    cb.on_step(self, row)
                stop = any(cb.should_stop() for cb in self.callbacks)
            reason = STOP_COMPLETED if self.done() else STOP_INTERRUPTED
        finally:
            self.plant.halt(self.env, reason)  # (a real plate is levelled before anything else)
        completed = self.done()
        for cb in self.callbacks:
            cb.on_end(self, completed)
        return completed

    def step(self) -> dict[str, Any]:
        """One step (module docstring); returns its row."""
        s, ctrl, plant = self.state, self.controller, self.plant
        obs = s.obs
        t0 = time.perf_counter()
        action = np.asarray(ctrl.predict(obs[None]))[0]
        t1 = time.perf_counter()
        obs_next, reward, terminated, truncated, info = self.env.step(plant.env_action(action))
        obs_next = np.asarray(obs_next)
        t2 = time.perf_counter()
        ctrl.observe(obs_next[None], plant.controller_rewards(reward, info), info,
                     np.array([terminated]))
        t3 = time.perf_counter()
        row = plant.row(s.step, obs, action, obs_next, reward, info, terminated, truncated)
        row.update(plant.record_columns(self.kind.record(ctrl)))
        row.update(decision_us=((t1 - t0) + (t3 - t2)) * US_PER_S, episode=s.episode,
                   failed=bool(terminated))
        s.step += 1
        s.episode_step += 1
        if terminated or truncated or 0 < self.options.episode_steps <= s.episode_step:
            s.episode += 1
            s.episode_step = 0
            obs_next, _ = self.env.reset()
            ctrl.reset(batch=1)
        s.obs = np.asarray(obs_next)
        return row


class Recorder(Callback):
    """Keeps every row: the trajectory's columns (lists of Python scalars)."""

    def __init__(self, columns: Mapping[str, Sequence[Any]] | None = None):
        self.columns: dict[str, list[Any]] = {k: list(v) for k, v in (columns or {}).items()}

    def on_step(self, loop: ClosedLoop, row: Mapping[str, Any]) -> None:
        self.keep(row)

    def keep(self, row: Mapping[str, Any]) -> None:
        """Keep ``row`` (also one made outside the loop: a controller that runs its own
        training)."""
        if not self.columns:
            self.columns = {k: [] for k in row}
        elif len(row) != len(self.columns):
            missing = sorted(set(self.columns) ^ set(row))
            raise ValueError(f"step {row.get('step')}: its row's columns differ from the "
                             f"earlier rows' in {missing}")
        for k, v in row.items():
            self.columns[k].append(v)

    def arrays(self) -> dict[str, np.ndarray]:
        """The columns as arrays."""
        return {k: np.asarray(v) for k, v in self.columns.items()}

    def __len__(self) -> int:
        return len(next(iter(self.columns.values()), ()))


class StepHook(Callback):
    """Calls ``function(loop, row)`` after every step (a small observer without a class)."""

    def __init__(self, function: Callable[[ClosedLoop, Mapping[str, Any]], None]):
        self.function = function

    def on_step(self, loop: ClosedLoop, row: Mapping[str, Any]) -> None:
        self.function(loop, row)
