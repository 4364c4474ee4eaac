"""The ball on the two-axis plate: simulated (:class:`~snnctl.envs.BallOnPlateEnv`), or a real
plate over the serial line (``mode=serial``: :class:`~snnctl.hardware.SerialPlateEnv`), with
the same observation, action, reward and trajectory columns.

Trajectory columns of a step (units in the names; ``<a>`` is each axis, x then y):

* ``step``, ``t_s``: the step's index and the run's clock after it, ``(step + 1)`` control
  periods, s (it runs on across episodes: each episode's own clock is the env's ``t_s``);
* ``obs_<a>_m``, ``obs_v<a>_m_s``: the observation the controller acted on (measured
  position, observed velocity) before the step;
* ``<a>_m``, ``v<a>_m_s``: the observation after the step; ``true_<a>_m``: the ball's true
  position after it (what the metrics score; a real plate's is the measured one);
* ``target_<a>_m``; ``tilt_cmd_<a>_rad``: the tilt commanded (after the limits);
* ``action_<a>``: the controller's action, a fraction of the largest tilt in [-1, 1];
* ``env_reward_<a>``: the env's per-axis reward (the paper's shaped reward);
* ``in_target``: every axis within the target half width (true position); ``predicted``: a
  serial-line gap's step, observed by prediction;
* ``decision_us``, ``episode``, ``failed`` (the loop's), and what the controller records
  (the BDM-SNN: the state it decided on, whether it decided, the reward its rule received:
  :meth:`snnctl.controllers.base.ControllerKind.record`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from snnctl.envs.ball_on_plate import BallOnPlateEnv
from snnctl.hardware.serial_env import SerialPlateEnv
from snnctl.metrics import (
    AXES,
    MetricsParams,
    compute_metrics,
    eval_window,
    required_metric_keys,
)
from snnctl.physics.batch import BATCH_GROUP
from snnctl.physics.compiled import kernels_ready
from snnctl.physics.decision import DecisionParams
from snnctl.physics.observer import OBSERVER_GROUP
from snnctl.physics.params import PlantParams
from snnctl.physics.plant import PLANT_GROUP
from snnctl.plants.base import Plant, PlotJob
from snnctl.spec import RunSpec
from snnctl.tasks.plate import OBS_DIM

SERIAL_RECORD_FILE = "serial_record.json"
"""Where a serial run's link record is saved (on close and on a fatal link error)."""
AXIS_COLUMNS = ("obs_{a}_m", "obs_v{a}_m_s", "{a}_m", "true_{a}_m", "v{a}_m_s",
                "target_{a}_m", "tilt_cmd_{a}_rad", "action_{a}", "env_reward_{a}")
"""The per-axis columns of a step, as templates of the axis name (file order: by template,
then by axis)."""


def plate_columns(axes: tuple[str, ...]) -> tuple[str, ...]:
    """The standard trajectory columns of a plate with these ``axes``, in file order."""
    per_axis = tuple(t.format(a=a) for t in AXIS_COLUMNS for a in axes)
    return ("step", "t_s", *per_axis, "in_target", "predicted", "decision_us", "episode",
            "failed")


def _sim_env(spec: RunSpec, run_dir: Path | None) -> Any:
    return BallOnPlateEnv(params=spec.plant, decision=spec.task)


def _serial_env(spec: RunSpec, run_dir: Path | None) -> Any:
    config = spec.serial
    if run_dir is not None and not config.record_path:
        config = config.replace(record_path=str(Path(run_dir) / SERIAL_RECORD_FILE))
    return SerialPlateEnv(config, params=spec.plant, decision=spec.task)


TRAJECTORY_COLUMNS = plate_columns(AXES)
"""The plate's standard trajectory columns, in file order."""


ENVS: dict[str, Callable[[RunSpec, Path | None], Any]] = {
    "sim": _sim_env, "ppo": _sim_env, "serial": _serial_env}
"""The plate's env in each run mode: simulated, or the plate behind ``spec.serial``."""


def _figures() -> Any:
    """:mod:`snnctl.plants.plate_figures` (imported on first use: matplotlib costs ~1 s)."""
    from snnctl.plants import plate_figures  # matplotlib: loaded only to draw

    return plate_figures


class PlatePlant(Plant):
    """The ball on the plate (module docstring)."""

    name: ClassVar[str] = "plate"
    params_type: ClassVar[type] = PlantParams
    task_types: ClassVar[tuple[type, ...]] = (DecisionParams,)
    modes: ClassVar[tuple[str, ...]] = tuple(ENVS)
    axis_names: ClassVar[tuple[str, ...]] = AXES
    obs_dim: ClassVar[int] = OBS_DIM
    columns: ClassVar[tuple[str, ...]] = TRAJECTORY_COLUMNS
    metric_keys: ClassVar[tuple[str, ...]] = required_metric_keys(AXES)
    plant_axes: ClassVar[int] = 2
    """``PlantParams.axes`` of this kind (the beam's is 1)."""

    def __init__(self, spec: RunSpec):
        super().__init__(spec)
        self.target = np.asarray(spec.plant.target_m, dtype=np.float64)
        self.period_s = spec.plant.control_period_s
        self.n = len(self.axis_names)

    @classmethod
    def default_task(cls) -> str:
        return "paper"

    @classmethod
    def check(cls, spec: RunSpec) -> None:
        super().check(spec)
        if spec.plant.axes != cls.plant_axes:
            raise ValueError(f"plant.axes={spec.plant.axes}: the {cls.name} plant has "
                             f"{cls.plant_axes} axes (plant=beam is the one-axis "
                             f"ball-and-beam)")
        window = eval_window(spec.steps, spec.metrics.eval_window_frac)
        eval_steps = window.stop - window.start
        if eval_steps < spec.metrics.nperseg:
            raise ValueError(
                f"steps={spec.steps} gives an evaluation window of {eval_steps} steps "
                f"(eval.eval_window_frac={spec.metrics.eval_window_frac}), shorter than the "
                f"Welch segment eval.nperseg={spec.metrics.nperseg}; raise steps or lower "
                f"eval.nperseg")

    @classmethod
    def metrics_params(cls, plant: Any, task: Any, values: Mapping[str, Any]) -> MetricsParams:
        return MetricsParams(**{**values, "fs_hz": 1.0 / plant.control_period_s,
                                "target_half_width_m": task.d_target_m})

    def warm_kernels(self) -> None:
        for group in (PLANT_GROUP, OBSERVER_GROUP, BATCH_GROUP):
            kernels_ready(group)

    def make_env(self, run_dir: Path | None) -> Any:
        return ENVS[self.spec.mode](self.spec, run_dir)

    def halt(self, env: Any, reason: str) -> None:
        env.unwrapped.level(reason)    # (both plate envs: a real plate's sends LEVEL)

    def env_action(self, action: np.ndarray) -> Any:
        return np.asarray(action, dtype=np.float32)

    def controller_rewards(self, reward: float, info: Mapping[str, Any]) -> np.ndarray:
        return np.asarray(info["axis_reward"])[None]

    def zero_rewards(self) -> np.ndarray:
        return np.zeros((1, len(AXES)))          # (the env rewards both axes, a beam too)

    def row(self, step: int, obs: np.ndarray, action: np.ndarray, obs_next: np.ndarray,
            reward: float, info: Mapping[str, Any], terminated: bool, truncated: bool
            ) -> dict[str, Any]:
        pos, cmd = np.asarray(info["pos_m"]), np.asarray(info["cmd_rad"])
        a = np.asarray(action, dtype=np.float64)
        env_reward = np.asarray(info["axis_reward"], dtype=np.float64)
        row: dict[str, Any] = {"step": step, "t_s": (step + 1) * self.period_s}
        for k, ax in enumerate(self.axis_names):
            row[f"obs_{ax}_m"] = float(obs[k])
            row[f"obs_v{ax}_m_s"] = float(obs[2 + k])
            row[f"{ax}_m"] = float(obs_next[k])
            row[f"true_{ax}_m"] = float(pos[k])
            row[f"v{ax}_m_s"] = float(obs_next[2 + k])
            row[f"target_{ax}_m"] = float(self.target[k])
            row[f"tilt_cmd_{ax}_rad"] = float(cmd[k])
            row[f"action_{ax}"] = float(a[k])
            row[f"env_reward_{ax}"] = float(env_reward[k])
        row["in_target"] = bool(info["in_target"])
        row["predicted"] = bool(info.get("predicted", False))
        return row

    def summary(self, row: Mapping[str, Any]) -> dict[str, float]:
        out = {"in_target": float(row["in_target"])}
        for ax in self.axis_names:
            out[f"env_reward/{ax}"] = row[f"env_reward_{ax}"]
            out[f"error_m/{ax}"] = row[f"true_{ax}_m"] - row[f"target_{ax}_m"]
        return out

    def metrics(self, traj: Mapping[str, np.ndarray], meta: dict[str, Any]) -> dict[str, Any]:
        return compute_metrics(traj, self.spec.metrics, meta=meta, axes=self.axis_names)

    def plot_job(self, run_dir: Path) -> PlotJob:
        # The evaluation parameters and the label are given, so it can draw while the
        # metrics are computed.
        return PlotJob(self.name, {"run_dir": str(run_dir),
                                   "params": self.spec.metrics.to_dict(),
                                   "label": self.spec.controller}, needs_metrics=False)

    @classmethod
    def draw(cls, **kwargs: Any) -> list[Path]:
        return _figures().plot_run(axes=cls.axis_names, **kwargs)

    @classmethod
    def warm_up(cls) -> None:
        _figures().warm_up(axes=cls.axis_names)

    @classmethod
    def comparison_figures(cls, out: Path, groups: Any) -> tuple[list[Path], list[str]]:
        """The comparison report's overlay figures of groups of this plant's runs
        (:func:`snnctl.plants.plate_figures.comparison_figures`)."""
        return _figures().comparison_figures(out, groups, axes=cls.axis_names)
