"""Tasks: what a spiking controller's networks see, do and are rewarded for on one plant.

A task defines four things, so that the BDM-SNN and its R-STDP stay the same on every plant
(the paper's cross-task claim):

* how an observation becomes one discrete state per network (:meth:`Task.encode`);
* how the networks' actions become the env's action (:meth:`Task.act`);
* the reward that reaches the dopamine (:meth:`Task.reward` when the env's answer is known,
  or :meth:`Task.shaped_reward` once the next observation is, for potential-based rewards);
* which env it runs on (:meth:`Task.make_env`).

Tasks are stateful per env (a Smith predictor knows the commands sent): :meth:`Task.reset`
starts episodes, :meth:`Task.state_dict` / :meth:`Task.load_state_dict` keep a run exact.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np


def observation_batch(obs: np.ndarray, dim: int, what: str) -> np.ndarray:
    """Observations as a float64 ``(B, dim)`` array (a single ``(dim,)`` becomes ``(1, dim)``);
    another shape raises ``ValueError`` naming it and ``what`` (the task) expects."""
    o = np.asarray(obs, dtype=np.float64)
    if o.ndim == 1:
        o = o[None]
    if o.ndim != 2 or o.shape[1] != dim:
        raise ValueError(f"{what} observations must have shape (B, {dim}) or ({dim},); got "
                         f"{o.shape} (the env's observation space and the task's encoder "
                         f"differ)")
    return o


@runtime_checkable
class Task(Protocol):
    """The decision problem of a plant, for a controller of ``n_networks`` networks per env."""

    name: str
    n_networks: int
    """Networks per env (one per controlled axis)."""
    n_states: int
    """States per network."""
    n_actions: int
    """Actions per network."""
    hold_steps: int
    """Control steps a decision holds its action (semi-MDP credit)."""
    shaped: bool
    """The reward is potential-based: :meth:`shaped_reward` completes it from the next
    observation's potential (:meth:`reward` returns only the terminal rows' part)."""
    overrides: np.ndarray | None
    """(B, n_networks) bool: the last :meth:`act` sent a protective reflex's action instead
    of the network's there (its decision is not credited); None: the task has no reflex."""

    def reset(self, batch: int, rows: np.ndarray | None = None) -> None:
        """New episodes for ``rows`` (B,) bool of ``batch`` envs (None: all, resized)."""

    def encode(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """(B, n_networks) int64 states of observations (B, ...), and the potential of each
        (B, n_networks) for shaped rewards (None otherwise)."""

    def act(self, actions: np.ndarray, states: np.ndarray, active: np.ndarray) -> np.ndarray:
        """The env's action (B, ...) for the networks' actions (B, n_networks) taken in
        ``states`` (envs where ``active`` (B,) is False get the neutral action: a plate reset
        in the middle of a hold waits for the next decision); the task records what it sent
        (its predictor)."""

    def reward(self, env_reward: np.ndarray, info: Mapping[str, Any], terminated: np.ndarray,
               potential: np.ndarray | None, gamma: float) -> np.ndarray:
        """(B, n_networks) reward of the step that just ended, from the env's answer; for a
        shaped task only the rows that ``terminated`` (Phi(terminal) = 0) are complete."""

    def shaped_reward(self, potential_prev: np.ndarray, potential: np.ndarray,
                      gamma: float) -> np.ndarray:
        """(B, n_networks) the potential-based reward of a step that did not end the episode."""

    def state_dict(self) -> dict[str, Any]:
        """Plain data (arrays) of the task's per-env state."""

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict`."""


TaskFactory = Callable[[Any, Any], Task]
"""Builds a task from (plant parameters, task config)."""


class TaskKind(NamedTuple):
    """A kind of task (``task.kind``): the dataclass of its config and how it is built."""

    name: str
    config_type: type
    factory: TaskFactory


TASKS: dict[str, TaskKind] = {}
"""The task kinds by name (:func:`register_task`)."""


def register_task(name: str, config_type: type, factory: TaskFactory) -> None:
    """Make ``task.kind=<name>`` (configs of ``config_type``) buildable by :func:`make_task`."""
    TASKS[name] = TaskKind(name, config_type, factory)


def task_kind(name: str) -> TaskKind:
    """The task kind ``name``; ``ValueError`` naming the allowed ones for another."""
    if name not in TASKS:
        raise ValueError(f"task.kind={name!r} is unknown; allowed: {sorted(TASKS)}")
    return TASKS[name]


def make_task(plant: Any, params: Any) -> Task:
    """The task of a run: its task config ``params`` (a plate's
    :class:`~snnctl.physics.decision.DecisionParams` with its ``plant``, or
    :class:`~snnctl.tasks.cartpole.CartPoleParams`), by the registered kind of its type."""
    for kind in TASKS.values():
        if type(params) is kind.config_type:
            return kind.factory(plant, params)
    raise ValueError(f"no task for a {type(params).__name__} config; allowed: "
                     f"{sorted(k.config_type.__name__ for k in TASKS.values())}")
