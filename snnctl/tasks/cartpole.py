"""Gymnasium's CartPole-v1 as a task of one BDM-SNN: BOXES states, two actions, the failure
signal (Barto, Sutton & Anderson 1983, on the unmodified Gymnasium env).

Encoding: the observation (cart position x, velocity x_dot, pole angle theta, angular velocity
theta_dot) is binned per variable by the edges below (Barto et al.'s 3 x 3 x 6 x 3 = 162
boxes by default); the state is the box index. Decoding: action 0 pushes the cart left, 1
right (the env's own actions). Reward: ``"failure"`` (default) is -1 when the pole falls or
the cart leaves the track (terminated) and 0 otherwise, so that the TD critic learns how far
each box is from failure; ``"env"`` is the env's own +1 per step. A truncated episode (500
steps) is not a failure.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from snnctl.tasks.base import observation_batch

DEG = math.pi / 180.0
"""Radians per degree (Barto et al. give their box edges in degrees)."""
REWARDS = ("failure", "env")
OBS_DIM = 4
"""CartPole's observation: [x_m, x_dot_m_s, theta_rad, theta_dot_rad_s]."""


@dataclass(frozen=True)
class CartPoleParams:
    """The CartPole task (the env is the plant's, :class:`snnctl.envs.cartpole.
    CartPoleEnvParams`): BOXES edges (sorted, each variable's bins between and
    beyond them) and reward. Solved: the mean return of the last ``solved_window`` episodes
    reaches ``solved_return`` (Gymnasium's definition for CartPole-v1)."""

    x_edges_m: tuple[float, ...] = (-0.8, 0.8)
    """Cart position bin edges."""
    x_dot_edges_m_s: tuple[float, ...] = (-0.5, 0.5)
    """Cart velocity bin edges."""
    theta_edges_rad: tuple[float, ...] = (-6 * DEG, -1 * DEG, 0.0, 1 * DEG, 6 * DEG)
    """Pole angle bin edges."""
    theta_dot_edges_rad_s: tuple[float, ...] = (-50 * DEG, 50 * DEG)
    """Pole angular velocity bin edges."""
    reward: str = "failure"
    """"failure": -1 at a failure, else 0; "env": the env's reward (+1 per step)."""
    solved_return: float = 475.0
    """Mean return that counts as solved."""
    solved_window: int = 100
    """Consecutive episodes the mean is taken over."""
    hold_steps: int = 1
    """Env steps a decision holds its action (1: a decision every step, 50 Hz)."""

    def __post_init__(self) -> None:
        if self.reward not in REWARDS:
            raise ValueError(f"reward={self.reward!r} is not allowed; allowed: {REWARDS}")
        for name in ("x_edges_m", "x_dot_edges_m_s", "theta_edges_rad", "theta_dot_edges_rad_s"):
            v = getattr(self, name)
            try:
                edges = tuple(float(x) for x in v)
            except (TypeError, ValueError):
                raise ValueError(f"{name}={v!r} must be a list of numbers") from None
            if not edges or not all(map(math.isfinite, edges)) \
                    or any(b <= a for a, b in zip(edges, edges[1:])):
                raise ValueError(f"{name}={v!r} must be a non-empty list of finite, strictly "
                                 f"increasing edges (an empty bin otherwise)")
            object.__setattr__(self, name, edges)
        if not isinstance(self.hold_steps, int) or isinstance(self.hold_steps, bool) \
                or self.hold_steps < 1:
            raise ValueError(f"hold_steps={self.hold_steps!r} must be an integer >= 1")
        if not isinstance(self.solved_window, int) or self.solved_window < 1:
            raise ValueError(f"solved_window={self.solved_window!r} must be an integer >= 1")
        if not math.isfinite(self.solved_return):
            raise ValueError(f"solved_return={self.solved_return!r} must be finite")

    @property
    def edges(self) -> tuple[tuple[float, ...], ...]:
        """The edges of (x, x_dot, theta, theta_dot), in the observation's order."""
        return (self.x_edges_m, self.x_dot_edges_m_s, self.theta_edges_rad,
                self.theta_dot_edges_rad_s)

    @property
    def n_states(self) -> int:
        return int(np.prod([len(e) + 1 for e in self.edges]))

    def replace(self, **changes: Any) -> CartPoleParams:
        return dataclasses.replace(self, **changes)


def boxes(obs: np.ndarray, params: CartPoleParams) -> np.ndarray:
    """(B,) box index of each observation (B, 4): row-major over the variables' bins (a value
    on an edge falls in the lower bin)."""
    o = observation_batch(obs, OBS_DIM, "CartPole")
    index = np.zeros(o.shape[0], dtype=np.int64)
    for k, edges in enumerate(params.edges):
        index = index * (len(edges) + 1) + np.searchsorted(np.asarray(edges), o[:, k])
    return index


def solved_at_episode(returns: np.ndarray, params: CartPoleParams) -> int | None:
    """The first episode (1-based) at which the mean return of the last ``solved_window``
    episodes is >= ``solved_return``, or None."""
    r = np.asarray(returns, dtype=np.float64)
    w = params.solved_window
    if r.shape[0] < w:
        return None
    mean = np.convolve(r, np.ones(w) / w, mode="valid")
    hit = np.flatnonzero(mean >= params.solved_return)
    return int(hit[0] + w) if hit.size else None


class CartPoleTask:
    """One network; BOXES states; push left / right; the failure signal (module docstring)."""

    name = "cartpole"
    n_networks = 1
    n_actions = 2
    shaped = False
    overrides: np.ndarray | None = None
    """No protective reflex."""

    def __init__(self, params: CartPoleParams):
        self.params = params
        self.n_states = params.n_states
        self.hold_steps = params.hold_steps

    def reset(self, batch: int, rows: np.ndarray | None = None) -> None:
        pass

    def encode(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        return boxes(obs, self.params)[:, None], None

    def act(self, actions: np.ndarray, states: np.ndarray, active: np.ndarray) -> np.ndarray:
        return np.asarray(actions, dtype=np.int64)[:, 0]

    def reward(self, env_reward: np.ndarray, info: Mapping[str, Any], terminated: np.ndarray,
               potential: np.ndarray | None, gamma: float) -> np.ndarray:
        term = np.asarray(terminated, dtype=bool).reshape(-1, 1)
        if self.params.reward == "failure":
            return np.where(term, -1.0, 0.0)
        return np.asarray(env_reward, dtype=np.float64).reshape(-1, 1)

    def shaped_reward(self, potential_prev: np.ndarray, potential: np.ndarray,
                      gamma: float) -> np.ndarray:
        raise ValueError("the CartPole task has no shaped reward")

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        pass
