"""Gymnasium's CartPole-v1, unmodified (:func:`snnctl.envs.cartpole.make_cartpole`): scored by
its episodes' returns and the episode at which it is solved.

Trajectory columns of a step: ``step``; ``x_m``, ``x_dot_m_s``, ``theta_rad``,
``theta_dot_rad_s``: the observation after the step; ``action``: the env's action (0 pushes the
cart left, 1 right); ``env_reward``: the env's reward (+1 per step); ``done``: the episode
ended (terminated or truncated); ``decision_us``, ``episode``, ``failed`` (the loop's); and
what the controller records (the BDM-SNN: ``state``, the box it decided in, ``decided``, and
``reward``, the reward its rule received: -1 at a failure by default). A run on several envs
(PPO's training) adds ``env``, the env of the row.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from snnctl.envs.cartpole import CartPoleEnvParams, make_cartpole
from snnctl.plants.base import Plant, PlotJob
from snnctl.spec import RunSpec
from snnctl.tasks.cartpole import OBS_DIM, CartPoleParams, solved_at_episode

COLUMNS = ("step", "x_m", "x_dot_m_s", "theta_rad", "theta_dot_rad_s", "action",
           "env_reward", "done", "decision_us", "episode", "failed")
"""Standard columns of a CartPole run's ``trajectory.csv``, in file order."""
METRIC_KEYS = ("episodes", "episode_returns", "solved_at_episode", "env_steps_to_solve",
               "decision_us_p50", "decision_us_p99", "steps", "seed", "controller", "mode",
               "completed")
"""Keys every CartPole run's ``metrics.json`` has."""


class CartPolePlant(Plant):
    """CartPole (module docstring)."""

    name: ClassVar[str] = "cartpole"
    params_type: ClassVar[type] = CartPoleEnvParams
    task_types: ClassVar[tuple[type, ...]] = (CartPoleParams,)
    modes: ClassVar[tuple[str, ...]] = ("sim",)
    axis_names: ClassVar[tuple[str, ...]] = ("",)
    obs_dim: ClassVar[int] = OBS_DIM
    episodic: ClassVar[bool] = True
    columns: ClassVar[tuple[str, ...]] = COLUMNS
    metric_keys: ClassVar[tuple[str, ...]] = METRIC_KEYS

    def __init__(self, spec: RunSpec):
        super().__init__(spec)
        self.params: CartPoleParams = spec.task

    def make_env(self, run_dir: Path | None) -> Any:
        return make_cartpole(self.spec.plant)

    def env_action(self, action: np.ndarray) -> Any:
        return int(np.asarray(action).reshape(-1)[0])

    def controller_rewards(self, reward: float, info: Mapping[str, Any]) -> np.ndarray:
        return np.array([[float(reward)]])

    def row(self, step: int, obs: np.ndarray, action: np.ndarray, obs_next: np.ndarray,
            reward: float, info: Mapping[str, Any], terminated: bool, truncated: bool
            ) -> dict[str, Any]:
        return {
            "step": step, "x_m": float(obs_next[0]), "x_dot_m_s": float(obs_next[1]),
            "theta_rad": float(obs_next[2]), "theta_dot_rad_s": float(obs_next[3]),
            "action": int(np.asarray(action).reshape(-1)[0]), "env_reward": float(reward),
            "done": bool(terminated or truncated),
        }

    def summary(self, row: Mapping[str, Any]) -> dict[str, float]:
        return {"env_reward": row["env_reward"], "theta_rad": row["theta_rad"]}

    def metrics(self, traj: Mapping[str, np.ndarray], meta: dict[str, Any]) -> dict[str, Any]:
        returns, ends = episode_ends(traj)
        solved = solved_at_episode(returns, self.params)
        w = self.params.solved_window
        out: dict[str, Any] = dict(meta)
        out.update({
            "steps": int(len(traj.get("step", []))), "episodes": int(len(returns)),
            "episode_returns": [float(r) for r in returns],
            "solved_at_episode": solved,
            "env_steps_to_solve": None if solved is None else int(ends[solved - 1] + 1),
            "mean_return_last_window": (float(np.mean(returns[-w:])) if len(returns) else None),
            "solved_return": self.params.solved_return, "solved_window": w,
        })
        out.update(self.latency(traj))
        return out

    def plot_job(self, run_dir: Path) -> PlotJob:
        # The returns figure reads the episode returns from metrics.json.
        return PlotJob(self.name, {"run_dir": str(run_dir)}, needs_metrics=True)

    @classmethod
    def draw(cls, **kwargs: Any) -> list[Path]:
        from snnctl.plants import cartpole_figures  # matplotlib: loaded only to draw

        return cartpole_figures.plot_returns(**kwargs)


def episode_ends(traj: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(E,) returns and (E,) end rows of every finished episode of an episodic trajectory, in
    the order they ended: ``env_reward`` summed up to each ``done`` per env (the ``env``
    column of a run on several envs; one env without it). Unfinished episodes are left out."""
    r = np.asarray(traj.get("env_reward", []), dtype=np.float64)
    done = np.asarray(traj.get("done", []), dtype=bool)
    env = np.asarray(traj.get("env", np.zeros(r.shape[0])), dtype=np.int64)
    returns, rows = [], []
    for e in np.unique(env):
        idx = np.flatnonzero(env == e)
        total = 0.0
        for i in idx:
            total += r[i]
            if done[i]:
                returns.append(total)
                rows.append(i)
                total = 0.0
    order = np.argsort(rows, kind="stable")
    return np.asarray(returns)[order], np.asarray(rows, dtype=np.int64)[order]
