"""The controller protocol every controller implements (SNN, PPO, PD, LQR, reference).

A controller maps a batch of observations ``(B, 4)`` = ``[x_m, y_m, vx_m_s, vy_m_s]`` (the
env's observation: measured position, observed velocity) to a batch of actions ``(B, 2)`` in
[-1, 1] (tilt command as a fraction of ``max_tilt_rad``, x then y). Online learners also take
the per-axis reward of the step that followed their last action through :meth:`observe`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

import numpy as np

from snnctl.physics import decision as dp
from snnctl.physics.params import PlantParams
from snnctl.tasks.plate import as_batch


@runtime_checkable
class Controller(Protocol):
    """What the runner, the evaluator and the serial backend call."""

    name: str
    """Short name used in run folders and reports (e.g. ``"bdm_snn"``, ``"lqr"``)."""

    def reset(self, batch: int = 1, seed: int | None = None) -> None:
        """Start new episodes for ``batch`` plates; learned weights are kept."""

    def predict(self, obs: np.ndarray) -> np.ndarray:
        """Actions ``(B, 2)`` in [-1, 1] for observations ``(B, 4)``."""

    def observe(self, axis_reward: np.ndarray, info: Mapping[str, Any],
                terminated: np.ndarray) -> None:
        """Per-axis rewards ``(B, 2)`` of the step after the last ``predict``; learners learn."""

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to reproduce the controller exactly (weights, rule state, RNG)."""

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned."""


class RegionPolicyController:
    """A fixed (non-learning) policy over the per-axis discrete states.

    Each axis takes the action ``policy[state]`` and the decoder's tilt magnitude of the
    state's region. With the default policy (:func:`snnctl.physics.decision.correct_action`) this
    is the hand-written reference of what the SNN should learn.
    """

    name = "region_policy"

    def __init__(self, plant: PlantParams, decision: dp.DecisionParams,
                 policy: np.ndarray | None = None):
        self.plant = plant
        self.decision = decision
        states = np.arange(decision.n_states)
        self.policy = (dp.correct_action(states, decision) if policy is None
                       else np.asarray(policy, dtype=np.int64))
        if self.policy.shape != (decision.n_states,) or not np.isin(self.policy, (0, 1)).all():
            raise ValueError(f"policy={policy!r} must give action 0 or 1 for each of the "
                             f"{decision.n_states} states")
        self.target = np.asarray(plant.target_m, dtype=np.float64)

    def reset(self, batch: int = 1, seed: int | None = None) -> None:
        pass

    def predict(self, obs: np.ndarray) -> np.ndarray:
        o = as_batch(obs)
        state = dp.discretise(o[:, :2] - self.target, o[:, 2:], self.decision)
        tilt = dp.decode_action(self.policy[state], state, self.decision)
        return np.clip(tilt / self.plant.max_tilt_rad, -1.0, 1.0)

    def observe(self, axis_reward, info, terminated) -> None:
        pass

    def state_dict(self) -> dict[str, Any]:
        return {"policy": self.policy.copy()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.policy = np.asarray(state["policy"], dtype=np.int64)
