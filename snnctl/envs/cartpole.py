"""Gymnasium's CartPole-v1, unmodified, with its state as plain data (for checkpoints).

:func:`make_cartpole` builds ``gymnasium.make(env_id)`` inside :class:`CartPoleRun`, a thin
wrapper that adds ``get_state`` / ``set_state`` (the pole's state, the env's random stream
and the time-limit counter, as tensors and ``bit_generator.state`` dicts) so that an
interrupted run resumes bit for bit. Nothing of the env's dynamics is changed.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.envs.classic_control.cartpole import CartPoleEnv

from snnctl.physics.state_io import generator_from_data, generator_to_data

STATE_KEYS = ("state", "steps_beyond_terminated", "elapsed_steps", "np_random")
"""Keys of :meth:`CartPoleRun.get_state`."""
CONTROL_PERIOD_S = 0.02
"""Gymnasium's CartPole time step (its ``tau``), s: one decision every 20 ms, 50 Hz."""
ENV_IDS = ("CartPole-v1", "CartPole-v0")
"""The Gymnasium ids a CartPole plant runs (the same dynamics: v1 ends an episode after 500
steps and solves at a mean return of 475, v0 after 200 and 195)."""


@dataclass(frozen=True)
class CartPoleEnvParams:
    """The CartPole plant (``plant=cartpole``): which of Gymnasium's CartPole envs, unmodified.
    """

    env_id: str = "CartPole-v1"
    """The Gymnasium env, one of :data:`ENV_IDS`."""

    def __post_init__(self) -> None:
        if self.env_id not in ENV_IDS:
            raise ValueError(f"env_id={self.env_id!r} is not allowed; allowed: {ENV_IDS}")

    @property
    def control_period_s(self) -> float:
        """The env's time step, s (Gymnasium's ``tau``)."""
        return CONTROL_PERIOD_S


def _time_limit(env: gym.Env) -> Any:
    """The ``TimeLimit`` wrapper in ``env``'s chain (None if there is none)."""
    while isinstance(env, gym.Wrapper):
        if isinstance(env, gym.wrappers.TimeLimit):
            return env
        env = env.env
    return None


class CartPoleRun(gym.Wrapper):
    """The env unchanged, plus its state as plain data."""

    def get_state(self) -> dict[str, Any]:
        inner = self.env.unwrapped
        limit = _time_limit(self.env)
        state = getattr(inner, "state", None)
        beyond = getattr(inner, "steps_beyond_terminated", None)
        return {
            "state": None if state is None else torch.as_tensor(np.array(state, np.float64)),
            "steps_beyond_terminated": -1 if beyond is None else int(beyond),
            "elapsed_steps": 0 if limit is None else int(limit._elapsed_steps or 0),
            "np_random": generator_to_data(inner.np_random),
        }

    def set_state(self, data: Mapping[str, Any]) -> None:
        if not isinstance(data, Mapping) or set(data) != set(STATE_KEYS):
            raise ValueError(f"CartPole state must be a dict of {list(STATE_KEYS)}; got "
                             f"{sorted(data) if isinstance(data, Mapping) else type(data)}")
        inner = self.env.unwrapped
        if not isinstance(inner, CartPoleEnv):
            raise ValueError(f"set_state needs a CartPole env; this one is "
                             f"{type(inner).__name__}")
        state = data["state"]
        if state is not None:
            arr = torch.as_tensor(state).numpy().astype(np.float64)
            if arr.shape != (4,) or not np.all(np.isfinite(arr)):
                raise ValueError(f"CartPole state must be 4 finite numbers; got {arr!r}")
            inner.state = arr
        beyond = int(data["steps_beyond_terminated"])
        inner.steps_beyond_terminated = (
            None if beyond < 0 else beyond)  # type: ignore[assignment]  # gymnasium: None-only
        limit = _time_limit(self.env)
        if limit is not None:
            limit._elapsed_steps = int(data["elapsed_steps"])
        inner.np_random = generator_from_data(data["np_random"], "CartPole np_random")


def make_cartpole(params: CartPoleEnvParams) -> CartPoleRun:
    """``gymnasium.make(params.env_id)`` (CartPole-v1: 500-step episodes) with plain-data
    state."""
    return CartPoleRun(gym.make(params.env_id))

