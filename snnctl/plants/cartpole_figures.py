"""The figure of a CartPole run (``plots/episode_returns.png``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from snnctl.common.figures import FIG_SIZE_IN, layout, save_figure
from snnctl.common.io import PathLike
from snnctl.runfiles import METRICS_FILE, PLOTS_DIR, read_metrics_json

RETURNS_FILE = "episode_returns.png"
"""The figure of a CartPole run's episode returns."""


def plot_returns(run_dir: PathLike) -> list[Path]:
    """Write ``plots/episode_returns.png`` of an episodic run (CartPole): the return of each
    episode, their running mean over the solved window (over every episode so far until
    there are that many), and the solved level (from ``metrics.json``)."""
    run = Path(run_dir)
    metrics = read_metrics_json(run / METRICS_FILE, ("episode_returns",))
    returns = np.asarray(metrics.get("episode_returns", []), dtype=np.float64)
    w = int(metrics.get("solved_window", 100))
    level = float(metrics.get("solved_return", np.nan))
    fig = Figure(figsize=FIG_SIZE_IN)
    ax = fig.add_subplot(1, 1, 1)
    ep = np.arange(1, returns.shape[0] + 1)
    ax.plot(ep, returns, lw=0.8, color="0.6", label="episode return")
    if returns.shape[0]:
        ax.plot(ep, running_mean(returns, w), lw=1.6,
                label=f"mean of the last {w} (of all, before episode {w})")
    if np.isfinite(level):
        ax.axhline(level, color="k", ls="--", lw=0.8, label=f"solved ({level:g})")
    solved = metrics.get("solved_at_episode")
    if solved:
        ax.axvline(float(solved), color="tab:green", lw=0.8, label=f"solved at {solved}")
    ax.set_xlabel("episode")
    ax.set_ylabel("return")
    ax.set_title(f"{metrics.get('controller', run.name)}, seed {metrics.get('seed')}")
    ax.legend(loc="upper left", fontsize=8)
    layout(fig)
    return [save_figure(fig, run / PLOTS_DIR / RETURNS_FILE)]


def running_mean(returns: np.ndarray, window: int) -> np.ndarray:
    """(E,) mean of each episode's return and the ``window - 1`` before it (fewer at the
    start: all of them so far)."""
    c = np.concatenate([[0.0], np.cumsum(returns, dtype=np.float64)])
    k = np.arange(1, returns.shape[0] + 1)
    lo = np.maximum(k - window, 0)
    return (c[k] - c[lo]) / (k - lo)
