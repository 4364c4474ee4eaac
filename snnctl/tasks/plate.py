"""The ball-on-plate task: one network per axis, the decision problem of
:mod:`snnctl.physics.decision` (``task=paper``: the paper's regions, ``task=robust``: the
sliding variable, graded tilts, the Smith predictor, a potential-based reward, holds)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from snnctl.physics import decision as dp
from snnctl.physics.observer import (
    CommandModel,
    command_model_init,
    command_model_step,
    predict_ahead,
)
from snnctl.physics.params import PlantParams
from snnctl.tasks.base import observation_batch

AXES = 2
"""Networks per plate (x, y)."""
OBS_DIM = 4
"""The plate's observation: [x_m, y_m, vx_m_s, vy_m_s]."""


def as_batch(obs: np.ndarray) -> np.ndarray:
    """Plate observations as a float64 ``(B, 4)`` array (:func:`observation_batch`)."""
    return observation_batch(obs, OBS_DIM, "plate")


class PlateTask:
    """The plate's per-axis decision problem for B plates (see :mod:`snnctl.physics.decision`).

    Encoding: each axis' error e = position - target and observed velocity v (predicted over
    the command delay when ``decision.predict_delay``) become a state by
    :func:`~snnctl.physics.decision.discretise`. Decoding: the tilt of the action in its state
    (:func:`~snnctl.physics.decision.decode_action`) as a fraction of ``max_tilt_rad``; a
    decoder that reads the continuous sliding variable (``proportional``) takes that of the
    last encoded observation, so :meth:`act` follows the :meth:`encode` of the observation it
    acts on (as the controller calls them). Reward: the env's per-axis reward
    (``reward="paper"``) or the potential-based one, of the state predicted
    ``potential_lead_steps`` periods beyond the encoded one.
    """

    name = "plate"

    def __init__(self, plant: PlantParams, decision: dp.DecisionParams):
        decision.check_tilts(plant.max_tilt_rad)
        if decision.has_reflex and decision.reflex_edge_m >= plant.half_width_m:
            raise ValueError(f"reflex_edge_m={decision.reflex_edge_m!r} must lie inside the "
                             f"plate (half_width_m={plant.half_width_m!r})")
        self.plant, self.decision = plant, decision
        self.n_networks = plant.axes
        """One network per controlled axis (x, y; x only on a ball-and-beam)."""
        self.n_states, self.n_actions = decision.n_states, decision.n_actions
        self.hold_steps = decision.hold_steps
        self.shaped = decision.reward == "potential"
        self.target = np.asarray(plant.target_m, dtype=np.float64)
        self.commands: CommandModel = command_model_init(plant, 1)
        self.sigma = np.zeros((1, self.n_networks))
        """(B, N) the sliding variable of the last encoded observation (m)."""
        self.reflex = np.full((1, self.n_networks), np.nan)
        """(B, N) the reflex's tilt for the last encoded observation (rad; NaN: none)."""
        self.overrides: np.ndarray | None = (np.zeros((1, self.n_networks), dtype=bool)
                                             if decision.has_reflex else None)
        """(B, N) bool: the last :meth:`act` sent the reflex's tilt instead of the network's
        (None: no reflex)."""

    def reset(self, batch: int, rows: np.ndarray | None = None) -> None:
        if rows is None or self.commands.tilt_rad.shape[0] != batch:
            self.commands = command_model_init(self.plant, batch)
            return
        fresh = command_model_init(self.plant, int(np.count_nonzero(rows)))
        q, a = self.commands.queue_rad.copy(), self.commands.tilt_rad.copy()
        q[rows], a[rows] = fresh.queue_rad, fresh.tilt_rad
        self.commands = CommandModel(queue_rad=q, tilt_rad=a)

    def error_velocity(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(B, 2) error and velocity the decision reads (predicted when ``predict_delay``)."""
        o = as_batch(obs)
        e, v = o[:, :2] - self.target, o[:, 2:]
        if self.decision.predict_delay:
            if self.commands.tilt_rad.shape[0] != o.shape[0]:
                raise ValueError(f"got {o.shape[0]} observations for "
                                 f"{self.commands.tilt_rad.shape[0]} plates; reset first")
            p, v = predict_ahead(e + self.target, v, self.commands, self.plant)
            e = p - self.target
        return e, v

    def encode(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        e, v = self.error_velocity(obs)
        n = self.n_networks
        states = dp.discretise(e[:, :n], v[:, :n], self.decision)
        if self.decision.needs_sigma:
            self.sigma = dp.sliding_variable(e[:, :n], v[:, :n], self.decision)
        if self.decision.has_reflex:
            self.reflex = dp.reflex_tilt(e[:, :n] + self.target[:n], v[:, :n], self.decision)
        if not self.shaped:
            return states, None
        lead = self.decision.potential_lead_steps
        if lead:
            o = as_batch(obs)
            p, v = predict_ahead(o[:, :2], o[:, 2:], self.commands, self.plant, lead_steps=lead)
            e = p - self.target
        return states, dp.potential(e[:, :n], v[:, :n], self.decision)

    def act(self, actions: np.ndarray, states: np.ndarray, active: np.ndarray) -> np.ndarray:
        sigma = None
        if self.decision.needs_sigma:
            if self.sigma.shape != np.shape(actions):
                raise ValueError(f"the proportional decoder has the sliding variable of "
                                 f"{self.sigma.shape[0]} plates, the actions are for "
                                 f"{np.shape(actions)[0]}: encode the observation first")
            sigma = self.sigma
        tilt = dp.decode_action(actions, states, self.decision, sigma)
        if self.decision.has_reflex:
            if self.reflex.shape != tilt.shape:
                raise ValueError(f"the reflex has the state of {self.reflex.shape[0]} plates, "
                                 f"the actions are for {tilt.shape[0]}: encode first")
            over = np.isfinite(self.reflex) & np.asarray(active, dtype=bool)[:, None]
            tilt = np.where(over, self.reflex, tilt)
            self.overrides = over
        if self.n_networks < AXES:                     # a ball-and-beam: y is not driven
            tilt = np.concatenate([tilt, np.zeros((tilt.shape[0], AXES - tilt.shape[1]))], 1)
        cmd = np.minimum(np.maximum(tilt / self.plant.max_tilt_rad, -1.0), 1.0)
        if np.count_nonzero(active) != active.size:
            cmd = np.where(active[:, None], cmd, 0.0)
        if self.decision.predict_delay:
            self.commands = command_model_step(self.commands, cmd * self.plant.max_tilt_rad,
                                               self.plant)
        return cmd

    def reward(self, env_reward: np.ndarray, info: Mapping[str, Any], terminated: np.ndarray,
               potential: np.ndarray | None, gamma: float) -> np.ndarray:
        term = np.asarray(terminated, dtype=bool).reshape(-1)
        n = self.n_networks
        if not self.shaped:
            return np.asarray(env_reward, dtype=np.float64).reshape(-1, AXES)[:, :n]
        if potential is None:
            return np.zeros((term.shape[0], n))
        return dp.potential_reward(potential, np.zeros_like(potential),
                                   np.repeat(term[:, None], n, 1), self.decision, gamma)

    def shaped_reward(self, potential_prev: np.ndarray, potential: np.ndarray,
                      gamma: float) -> np.ndarray:
        return dp.potential_reward(potential_prev, potential, np.zeros(potential.shape, bool),
                                   self.decision, gamma)

    def state_dict(self) -> dict[str, Any]:
        return {"queue_rad": self.commands.queue_rad.copy(),
                "tilt_rad": self.commands.tilt_rad.copy()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.commands = CommandModel(
            queue_rad=np.array(state["queue_rad"], dtype=np.float64),
            tilt_rad=np.array(state["tilt_rad"], dtype=np.float64))
