"""What a run does on each kind of plant: its env, the trajectory row of a step, the scalars it
shows, its metrics and its plots. The runner (:mod:`snnctl.runs.session`) is the same for all.

* :class:`PlatePlant`: the ball on the plate (simulated, or a real plate over the serial
  line): every metric of ``shared/spec/metrics.md``.
* :class:`CartPolePlant`: Gymnasium's CartPole-v1: the return of every episode and the
  episode at which it is solved.

The kind follows from the run's task config (:func:`plant_for`).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from snnctl.metrics import REQUIRED_METRIC_KEYS, compute_metrics, latency_stats_us
from snnctl.physics.decision import DecisionParams
from snnctl.runs.files import CARTPOLE_COLUMNS, CARTPOLE_METRIC_KEYS, TRAJECTORY_COLUMNS
from snnctl.runs.plot_worker import PlotJob
from snnctl.spec import RunSpec
from snnctl.tasks.cartpole import CartPoleParams, solved_at_episode

SERIAL_RECORD_FILE = "serial_record.json"
"""Where a serial run's link record is saved (on close and on a fatal link error)."""


class Plant(Protocol):
    """The plant-specific part of a run."""

    kind: str
    columns: tuple[str, ...]
    """The standard columns of its ``trajectory.csv`` (:mod:`snnctl.runs.files`)."""
    metric_keys: tuple[str, ...]
    """The keys its ``metrics.json`` always has."""

    def make_env(self, spec: RunSpec, run_dir: Path | None) -> Any:
        """The run's env."""

    def env_action(self, action: np.ndarray) -> Any:
        """The env's action from a controller's action for one env (``predict(obs[None])[0]``)."""

    def controller_rewards(self, reward: float, info: Mapping[str, Any]) -> np.ndarray:
        """(1, N) what the controller's ``observe`` takes as its rewards for this step."""

    def row(self, step: int, obs: np.ndarray, action: np.ndarray, obs_next: np.ndarray,
            reward: float, info: Mapping[str, Any], terminated: bool, truncated: bool
            ) -> dict[str, Any]:
        """The trajectory row of one step (``step``, ``decision_us``, ``episode`` and ``failed``
        are the runner's)."""

    def summary(self, row: Mapping[str, Any]) -> dict[str, float]:
        """Per-step values the progress display averages and TensorBoard plots."""

    def metrics(self, traj: Mapping[str, np.ndarray], spec: RunSpec,
                meta: dict[str, Any]) -> dict[str, Any]:
        """``metrics.json`` of a run (``meta`` holds the run's description)."""

    def plot_job(self, run_dir: Path, spec: RunSpec) -> PlotJob:
        """The call that draws the run's figures in ``run_dir / "plots"``
        (:mod:`snnctl.runs.plot_worker` runs it)."""


class PlatePlant:
    """The ball on the plate: :class:`~snnctl.envs.BallOnPlateEnv`, or the plate behind
    ``spec.serial`` (``mode="serial"``)."""

    kind = "plate"
    columns: tuple[str, ...] = TRAJECTORY_COLUMNS
    metric_keys: tuple[str, ...] = REQUIRED_METRIC_KEYS

    def __init__(self, spec: RunSpec):
        self.target = np.asarray(spec.plant.target_m, dtype=np.float64)
        self.period_s = spec.plant.control_period_s
        self.task = spec.task

    def make_env(self, spec: RunSpec, run_dir: Path | None) -> Any:
        if spec.mode == "serial":
            from snnctl.hardware.serial_env import SerialPlateEnv
            config = spec.serial
            if run_dir is not None and not config.record_path:
                config = config.replace(record_path=str(Path(run_dir) / SERIAL_RECORD_FILE))
            return SerialPlateEnv(config, params=spec.plant, decision=spec.task)
        from snnctl.envs.ball_on_plate import BallOnPlateEnv
        return BallOnPlateEnv(params=spec.plant, decision=spec.task)

    def env_action(self, action: np.ndarray) -> Any:
        return np.asarray(action, dtype=np.float32)

    def controller_rewards(self, reward: float, info: Mapping[str, Any]) -> np.ndarray:
        return np.asarray(info["axis_reward"])[None]

    def row(self, step: int, obs: np.ndarray, action: np.ndarray, obs_next: np.ndarray,
            reward: float, info: Mapping[str, Any], terminated: bool, truncated: bool
            ) -> dict[str, Any]:
        from snnctl.physics import decision as dp

        state = dp.discretise(obs[:2] - self.target, obs[2:], self.task)
        pos, cmd = np.asarray(info["pos_m"]), np.asarray(info["cmd_rad"])
        a = np.asarray(action, dtype=np.float64)
        return {
            "step": step, "t_s": (step + 1) * self.period_s,
            "x_m": float(obs_next[0]), "y_m": float(obs_next[1]),
            "true_x_m": float(pos[0]), "true_y_m": float(pos[1]),
            "vx_m_s": float(obs_next[2]), "vy_m_s": float(obs_next[3]),
            "target_x_m": float(self.target[0]), "target_y_m": float(self.target[1]),
            "tilt_cmd_x_rad": float(cmd[0]), "tilt_cmd_y_rad": float(cmd[1]),
            "state_x": int(state[0]), "state_y": int(state[1]),
            "action_x": float(a[0]), "action_y": float(a[1]),
            "reward_x": float(info["axis_reward"][0]), "reward_y": float(info["axis_reward"][1]),
            "in_target": bool(info["in_target"]),
            "predicted": bool(info.get("predicted", False)),
        }

    def summary(self, row: Mapping[str, Any]) -> dict[str, float]:
        return {"in_target": float(row["in_target"]),
                "reward/x": row["reward_x"], "reward/y": row["reward_y"],
                "error_m/x": row["true_x_m"] - row["target_x_m"],
                "error_m/y": row["true_y_m"] - row["target_y_m"]}

    def metrics(self, traj: Mapping[str, np.ndarray], spec: RunSpec,
                meta: dict[str, Any]) -> dict[str, Any]:
        return compute_metrics(traj, spec.metrics, meta=meta)

    def plot_job(self, run_dir: Path, spec: RunSpec) -> PlotJob:
        # The evaluation parameters and label are given, so it can draw while the metrics
        # are computed.
        return PlotJob("plot_run", {"run_dir": str(run_dir), "params": spec.metrics.to_dict(),
                                    "label": spec.controller}, needs_metrics=False)


class CartPolePlant:
    """Gymnasium's CartPole-v1 (:func:`snnctl.envs.cartpole.make_cartpole`)."""

    kind = "cartpole"
    columns: tuple[str, ...] = CARTPOLE_COLUMNS
    metric_keys: tuple[str, ...] = CARTPOLE_METRIC_KEYS

    def __init__(self, spec: RunSpec):
        self.params: CartPoleParams = spec.task
        if spec.mode != "sim":
            raise ValueError(f"mode={spec.mode!r}: the CartPole task runs in mode=sim only")

    def make_env(self, spec: RunSpec, run_dir: Path | None) -> Any:
        from snnctl.envs.cartpole import make_cartpole
        return make_cartpole(self.params.env_id)

    def env_action(self, action: np.ndarray) -> Any:
        return int(np.asarray(action).reshape(-1)[0])

    def controller_rewards(self, reward: float, info: Mapping[str, Any]) -> np.ndarray:
        return np.array([[float(reward)]])

    def row(self, step: int, obs: np.ndarray, action: np.ndarray, obs_next: np.ndarray,
            reward: float, info: Mapping[str, Any], terminated: bool, truncated: bool
            ) -> dict[str, Any]:
        from snnctl.tasks.cartpole import boxes

        return {
            "step": step, "x_m": float(obs_next[0]), "x_dot_m_s": float(obs_next[1]),
            "theta_rad": float(obs_next[2]), "theta_dot_rad_s": float(obs_next[3]),
            "state": int(boxes(obs, self.params)[0]),
            "action": int(np.asarray(action).reshape(-1)[0]), "reward": float(reward),
            "done": bool(terminated or truncated),
        }

    def summary(self, row: Mapping[str, Any]) -> dict[str, float]:
        return {"reward": row["reward"], "theta_rad": row["theta_rad"]}

    def metrics(self, traj: Mapping[str, np.ndarray], spec: RunSpec,
                meta: dict[str, Any]) -> dict[str, Any]:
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
        lat = np.asarray(traj.get("decision_us", []), dtype=np.float64)
        for k, v in latency_stats_us(lat, spec.metrics.latency_percentiles).items():
            out[f"decision_us_{k}"] = v if np.isfinite(v) else None
        return out

    def plot_job(self, run_dir: Path, spec: RunSpec) -> PlotJob:
        # The returns figure reads the episode returns from metrics.json.
        return PlotJob("plot_returns", {"run_dir": str(run_dir)}, needs_metrics=True)


def episode_ends(traj: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(E,) returns and (E,) end rows of every finished episode of an episodic trajectory, in
    the order they ended: ``reward`` summed up to each ``done`` per env (the ``env`` column
    of a run on several envs; one env without it). Unfinished episodes are left out."""
    r = np.asarray(traj.get("reward", []), dtype=np.float64)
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


def plant_for(spec: RunSpec) -> Plant:
    """The plant of a run, by its task config."""
    if isinstance(spec.task, CartPoleParams):
        return CartPolePlant(spec)
    if isinstance(spec.task, DecisionParams):
        return PlatePlant(spec)
    raise ValueError(f"task {type(spec.task).__name__} runs on no plant; allowed: "
                     f"DecisionParams (the plate), CartPoleParams")
