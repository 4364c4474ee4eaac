"""Figures of one run (``plots/`` of a run folder) and of several overlaid (the comparison).

matplotlib's object API with the Agg canvas (no pyplot, no global backend state); every PNG is
written atomically. Each figure function takes a list of ``(label, trajectory)`` pairs so the
same drawing serves one run (one pair) and a comparison (one pair per group).

The error shown is the metrics' error: true position - target (m).
"""

from __future__ import annotations

import io
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from snnctl.common.io import PathLike, atomic_write_bytes
from snnctl.metrics import (
    MetricsParams,
    constant_axes,
    error_signal_m,
    eval_window,
    radial_error_m,
    welch_psd,
)
from snnctl.runs.files import (
    CARTPOLE_METRIC_KEYS,
    METRICS_FILE,
    PLOTS_DIR,
    TRAJECTORY_COLUMNS,
    TRAJECTORY_FILE,
    read_metrics_json,
    read_trajectory_csv,
)

if TYPE_CHECKING:  # the curves import this module: no import at run time
    from snnctl.experiments.curves import CurvePoint

DPI = 110
"""Resolution of the PNGs, dots per inch."""
FIG_SIZE_IN = (7.0, 4.5)
"""Size of the single-panel figures, inches (width, height)."""
FIG_SIZE_TWO_IN = (7.0, 6.5)
"""Size of the two-panel (x over y) figures, inches."""

FIGURE_FILES = ("trajectory.png", "distance_to_target.png", "error.png", "tilt_commands.png",
                "error_psd.png")
"""PNG file names written by :func:`plot_run` and :func:`write_overlay_figures`."""

MIN_PLOT_NPERSEG = 8
"""Shortest Welch segment (samples) a figure will draw a PSD with."""
PSD_DYNAMIC_RANGE = 1e12
"""The PSD figure's y axis spans at most this factor below its largest value (rounding
residue far below the signal is not drawn)."""
M_TO_MM = 1000.0
"""Millimetres per metre (figure labels)."""


Labelled = Sequence[tuple[str, Mapping[str, np.ndarray]]]


MARGINS = {"left": 0.13, "right": 0.97, "bottom": 0.11, "top": 0.92, "hspace": 0.38}
"""Fixed subplot margins (fractions of the figure): the figures have fixed sizes, and
``tight_layout`` measures every text's bounding box, which cost most of a run's plotting
time."""


def _layout(fig: Figure) -> None:
    fig.subplots_adjust(**MARGINS)


def save_figure(fig: Figure, path: Path) -> Path:
    """Write ``fig`` as a PNG to ``path`` atomically; returns the path."""
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    return atomic_write_bytes(path, buf.getvalue())


def _time(traj: Mapping[str, np.ndarray]) -> np.ndarray:
    return np.asarray(traj["t_s"], dtype=np.float64)


def figure_trajectory(runs: Labelled, target_half_width_m: float) -> Figure:
    """Ball path (true position) on the plate, with the target region of the first run."""
    fig = Figure(figsize=FIG_SIZE_IN)
    ax = fig.add_subplot(1, 1, 1)
    for label, traj in runs:
        x, y = np.asarray(traj["true_x_m"]), np.asarray(traj["true_y_m"])
        line, = ax.plot(x, y, lw=0.8, label=label)
        ax.plot(x[:1], y[:1], "o", color=line.get_color(), ms=5)
    if runs:
        tx, ty = float(runs[0][1]["target_x_m"][-1]), float(runs[0][1]["target_y_m"][-1])
        w = target_half_width_m
        ax.plot([tx - w, tx + w, tx + w, tx - w, tx - w], [ty - w, ty - w, ty + w, ty + w, ty - w],
                "k--", lw=1, label="target region")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("Ball trajectory on the plate (o: start)")
    ax.legend(fontsize=8)
    _layout(fig)
    return fig


def figure_distance(runs: Labelled, target_half_width_m: float) -> Figure:
    """Distance of the ball (true position) to the target over time."""
    fig = Figure(figsize=FIG_SIZE_IN)
    ax = fig.add_subplot(1, 1, 1)
    for label, traj in runs:
        ax.plot(_time(traj), radial_error_m(error_signal_m(traj)), lw=0.8, label=label)
    ax.axhline(target_half_width_m, color="k", ls="--", lw=1, label="target half width")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("distance to target (m)")
    ax.set_title("Distance to target")
    ax.legend(fontsize=8)
    _layout(fig)
    return fig


def _two_axis_figure(runs: Labelled, columns: tuple[str, str], ylabel: str, title: str
                     ) -> Figure:
    fig = Figure(figsize=FIG_SIZE_TWO_IN)
    axes = [fig.add_subplot(2, 1, k + 1) for k in range(2)]
    for k, ax in enumerate(axes):
        for label, traj in runs:
            ax.plot(_time(traj), np.asarray(traj[columns[k]]), lw=0.8, label=label)
        ax.set_ylabel(f"{'xy'[k]}: {ylabel}")
        ax.grid(True, lw=0.3)
    axes[0].set_title(title)
    axes[1].set_xlabel("t (s)")
    axes[0].legend(fontsize=8)
    _layout(fig)
    return fig


def figure_error(runs: Labelled) -> Figure:
    """Per-axis error (true position - target) over time."""
    with_err = []
    for label, traj in runs:
        e = error_signal_m(traj)
        t = dict(traj)
        t["error_x_m"], t["error_y_m"] = e[:, 0], e[:, 1]
        with_err.append((label, t))
    return _two_axis_figure(with_err, ("error_x_m", "error_y_m"), "error (m)",
                            "Position error per axis")


def figure_tilt(runs: Labelled) -> Figure:
    """Commanded tilts per axis over time."""
    return _two_axis_figure(runs, ("tilt_cmd_x_rad", "tilt_cmd_y_rad"), "tilt cmd (rad)",
                            "Commanded tilts")


class PlotPSD(NamedTuple):
    """The error PSD of one run for a figure."""

    f_hz: np.ndarray
    """(F,) frequencies, Hz."""
    psd: np.ndarray
    """(F, 2) per-axis PSD, m^2/Hz; NaN in the column of an axis whose error is constant."""
    nperseg: int
    """The Welch segment used (shorter than the metrics' for a short run)."""
    constant_m: tuple[float | None, float | None]
    """Per axis: the error's value (m) when it is constant over the evaluation window (a
    ball at rest in the friction dead zone: no spectrum, only rounding residue), else None."""


def psd_for_plot(traj: Mapping[str, np.ndarray], params: MetricsParams) -> PlotPSD:
    """Welch PSD of each axis' error over the evaluation window, for a figure.

    When the window is shorter than ``params.nperseg`` the figure uses the largest power of
    two that fits (>= 8) and says so in its title (the metrics themselves refuse such a
    signal). An axis whose error is constant over the window (the test of the metrics,
    :func:`~snnctl.metrics.constant_axes`) has no spectrum: its column is NaN and
    ``constant_m`` holds its value.
    """
    e = error_signal_m(traj)
    e_w = e[eval_window(e.shape[0], params.eval_window_frac)]
    nperseg = params.nperseg
    if e_w.shape[0] < nperseg:
        nperseg = 2 ** int(math.floor(math.log2(max(e_w.shape[0], 1))))
        if nperseg < MIN_PLOT_NPERSEG:
            raise ValueError(f"evaluation window of {e_w.shape[0]} samples is too short for "
                             f"an error PSD (need >= {MIN_PLOT_NPERSEG})")
    spectra = [welch_psd(e_w[:, k], params.fs_hz, nperseg, params.window, params.overlap_frac,
                         params.detrend) for k in range(2)]
    psd = np.stack([spectra[0][1], spectra[1][1]], axis=1)
    flat = constant_axes(e_w)
    psd[:, flat] = np.nan
    constant_x, constant_y = (float(e_w[0, k]) if flat[k] else None for k in range(2))
    return PlotPSD(spectra[0][0], psd, nperseg, (constant_x, constant_y))


def constant_note(label: str, axis: int, value_m: float | None = None) -> str:
    """The text a PSD figure shows for an axis without a spectrum."""
    where = "" if value_m is None else f" at {value_m * M_TO_MM:+.2f} mm"
    return (f"{label}: {'xy'[axis]} error constant{where} over the evaluation window "
            f"(ball at rest): no spectrum")


def figure_psd(spectra: Sequence[tuple[str, np.ndarray, np.ndarray]], cutoff_hz: float,
               note: str = "", axis_notes: Sequence[Sequence[str]] = ((), ())) -> Figure:
    """Per-axis error PSD, log-log, all entries overlaid, cut-off f_c marked.

    ``spectra``: ``(label, f_hz (F,), psd (F, 2))``; the DC bin is not drawn, nor a NaN
    column (an axis without a spectrum: ``axis_notes[k]`` says why, written on the axis).
    The y axis spans at most :data:`PSD_DYNAMIC_RANGE` below the largest value.
    """
    fig = Figure(figsize=FIG_SIZE_TWO_IN)
    first = fig.add_subplot(2, 1, 1)
    axes = [first, fig.add_subplot(2, 1, 2, sharex=first)]
    for k, ax in enumerate(axes):
        top = 0.0
        for label, f, p in spectra:
            sel = (f > 0) & np.isfinite(p[:, k]) & (p[:, k] > 0)
            if not sel.any():
                continue
            ax.loglog(f[sel], p[sel, k], lw=0.9, label=label)
            top = max(top, float(p[sel, k].max()))
        ax.axvline(cutoff_hz, color="k", ls="--", lw=1, label=f"f_c = {cutoff_hz:g} Hz")
        ax.set_xscale("log")
        ax.set_yscale("log")
        if top > 0:
            low = max(ax.get_ylim()[0], top / PSD_DYNAMIC_RANGE)
            ax.set_ylim(low, ax.get_ylim()[1])
        lines = list(axis_notes[k]) if k < len(axis_notes) else []
        if top == 0:            # nothing drawn: no scale to read, the note in the middle
            ax.set_yticks([])
            ax.set_yticks([], minor=True)
            lines = lines or ["no spectrum to draw"]
        if lines:
            ax.text(0.5 if top == 0 else 0.02, 0.5 if top == 0 else 0.04, "\n".join(lines),
                    transform=ax.transAxes, fontsize=8, va="center" if top == 0 else "bottom",
                    ha="center" if top == 0 else "left",
                    bbox=dict(boxstyle="round", facecolor="white", alpha=0.85, lw=0.5))
        ax.set_ylabel(f"{'xy'[k]}: PSD (m$^2$/Hz)")
        ax.grid(True, which="both", lw=0.3)
        ax.legend(fontsize=8, loc="upper right")
    axes[0].set_title("Error power spectral density (Welch)" + (f" {note}" if note else ""))
    axes[1].set_xlabel("f (Hz)")
    _layout(fig)
    return fig


def write_overlay_figures(out_dir: PathLike, runs: Labelled,
                          spectra: Sequence[tuple[str, np.ndarray, np.ndarray]],
                          params: MetricsParams, psd_note: str = "",
                          axis_notes: Sequence[Sequence[str]] = ((), ())) -> list[Path]:
    """Write the five figures of :data:`FIGURE_FILES` into ``out_dir``; returns their paths.

    ``runs`` feed the time-domain figures, ``spectra`` and ``axis_notes`` the PSD figure
    (see :func:`figure_psd`); ``params`` gives the target half width and the cut-off.
    """
    out = Path(out_dir)
    figures = overlay_figures(runs, spectra, params, psd_note, axis_notes)
    return [save_figure(fig, out / name) for fig, name in zip(figures, FIGURE_FILES)]


def overlay_figures(runs: Labelled, spectra: Sequence[tuple[str, np.ndarray, np.ndarray]],
                    params: MetricsParams, psd_note: str = "",
                    axis_notes: Sequence[Sequence[str]] = ((), ())) -> tuple[Figure, ...]:
    """The five figures of :data:`FIGURE_FILES` (see :func:`write_overlay_figures`)."""
    return (figure_trajectory(runs, params.target_half_width_m),
            figure_distance(runs, params.target_half_width_m),
            figure_error(runs), figure_tilt(runs),
            figure_psd(spectra, params.cutoff_hz, psd_note, axis_notes))


WARM_UP_STEPS = 5000
"""Length of :func:`warm_up`'s made-up run (a default run's)."""
WARM_UP_DECAY_S = 5.0
"""Time constant of its made-up ball's decaying oscillation, s."""
WARM_UP_AMPLITUDE_M = 0.05
"""Its initial amplitude, m."""
WARM_UP_FREQ_HZ = 0.5
"""Its frequency, Hz."""


def warm_up(params: MetricsParams | None = None) -> None:
    """Draw a run's five figures, in memory (nothing is written), for a made-up run: a ball in
    a decaying oscillation. The first figures of a process cost about twice the next (fonts,
    text layouts, the mathtext parser: all cached); the plot worker pays that while the run
    steps."""
    p = params or MetricsParams()
    t = (np.arange(WARM_UP_STEPS) + 1) / p.fs_hz
    traj = {c: np.zeros(WARM_UP_STEPS) for c in TRAJECTORY_COLUMNS}
    traj["step"], traj["t_s"] = np.arange(WARM_UP_STEPS, dtype=np.float64), t
    wave = WARM_UP_AMPLITUDE_M * np.exp(-t / WARM_UP_DECAY_S)
    traj["true_x_m"] = wave * np.cos(2 * np.pi * WARM_UP_FREQ_HZ * t)
    traj["true_y_m"] = wave * np.sin(2 * np.pi * WARM_UP_FREQ_HZ * t)
    traj["tilt_cmd_x_rad"], traj["tilt_cmd_y_rad"] = -traj["true_x_m"], -traj["true_y_m"]
    traj["x_m"], traj["y_m"] = traj["true_x_m"], traj["true_y_m"]
    psd = psd_for_plot(traj, p)
    for fig in overlay_figures([("warm-up", traj)], [("warm-up", psd.f_hz, psd.psd)], p):
        FigureCanvasAgg(fig)
        fig.savefig(io.BytesIO(), format="png", dpi=DPI)


def run_params(metrics: Mapping[str, object] | None) -> MetricsParams:
    """The :class:`MetricsParams` recorded in a run's metrics (``"params"``), else defaults."""
    params = metrics.get("params") if metrics else None
    if isinstance(params, Mapping):
        return MetricsParams.from_dict(params)
    return MetricsParams()


def plot_run(run_dir: PathLike, params: Mapping[str, object] | None = None,
             label: str | None = None) -> list[Path]:
    """Write ``plots/`` of one run folder: trajectory on the plate, distance to target and
    per-axis error over time, commanded tilts, error PSD per axis (the evaluation window).

    Reads ``trajectory.csv``; the evaluation ``params`` (:meth:`MetricsParams.to_dict`) and
    the run's ``label`` are the ones given, else those recorded in ``metrics.json`` when
    present (else :class:`MetricsParams` defaults and the folder's name). Returns the PNG
    paths.
    """
    run = Path(run_dir)
    traj = read_trajectory_csv(run / TRAJECTORY_FILE)
    metrics: dict[str, object] = {}
    if (params is None or label is None) and (run / METRICS_FILE).exists():
        metrics = read_metrics_json(run / METRICS_FILE)
    if params is not None:
        metrics["params"] = params
    evaluation = run_params(metrics)
    label = label if label is not None else str(metrics.get("controller", run.name))
    psd = psd_for_plot(traj, evaluation)
    note = "" if psd.nperseg == evaluation.nperseg else \
        f"(nperseg={psd.nperseg}: run shorter than {evaluation.nperseg})"
    axis_notes = [[constant_note(label, k, v)] if v is not None else [] for k, v in
                  enumerate(psd.constant_m)]
    return write_overlay_figures(run / PLOTS_DIR, [(label, traj)],
                                 [(label, psd.f_hz, psd.psd)], evaluation, note, axis_notes)


RETURNS_FILE = "episode_returns.png"
"""The figure of a CartPole run's episode returns."""


def plot_returns(run_dir: PathLike) -> list[Path]:
    """Write ``plots/episode_returns.png`` of an episodic run (CartPole): the return of each
    episode, the mean over the solved window, and the solved level (from ``metrics.json``)."""
    run = Path(run_dir)
    metrics = read_metrics_json(run / METRICS_FILE, CARTPOLE_METRIC_KEYS)
    returns = np.asarray(metrics.get("episode_returns", []), dtype=np.float64)
    w = int(metrics.get("solved_window", 100))
    level = float(metrics.get("solved_return", np.nan))
    fig = Figure(figsize=FIG_SIZE_IN)
    ax = fig.add_subplot(1, 1, 1)
    ep = np.arange(1, returns.shape[0] + 1)
    ax.plot(ep, returns, lw=0.8, color="0.6", label="episode return")
    if returns.shape[0] >= w:
        ax.plot(ep[w - 1:], np.convolve(returns, np.ones(w) / w, mode="valid"), lw=1.6,
                label=f"mean of the last {w}")
    if np.isfinite(level):
        ax.axhline(level, color="k", ls="--", lw=0.8, label=f"solved ({level:g})")
    solved = metrics.get("solved_at_episode")
    if solved:
        ax.axvline(float(solved), color="tab:green", lw=0.8, label=f"solved at {solved}")
    ax.set_xlabel("episode")
    ax.set_ylabel("return")
    ax.set_title(f"{metrics.get('controller', run.name)}, seed {metrics.get('seed')}")
    ax.legend(loc="upper left", fontsize=8)
    _layout(fig)
    return [save_figure(fig, run / PLOTS_DIR / RETURNS_FILE)]


# ----------------------------------------------------------------------------------------
# the learning curves (:mod:`.curves`)
CURVE_WIDTH_PER_PLATE_IN = 5.0
"""Width of one plate's column of the figure, inches."""
CURVE_HEIGHT_IN = 8.5
"""Height of the figure, inches."""


def figure_curves(points: Sequence[CurvePoint], target_frac: float) -> Figure:
    """Log-x curves: rows time in target, σ, falls; one column per plate; a line per
    method through its points' means (x: mean training env steps), a band of the CI."""
    from snnctl.experiments.curves import CURVE_METRICS, ROW_LABELS, TIME_IN_TARGET, plate_order

    plants = plate_order({p.plant for p in points})
    methods = sorted({p.controller for p in points})
    fig = Figure(figsize=(CURVE_WIDTH_PER_PLATE_IN * max(1, len(plants)), CURVE_HEIGHT_IN))
    axes = fig.subplots(len(CURVE_METRICS), max(1, len(plants)), squeeze=False,
                        sharex="col")
    colors = {m: f"C{i}" for i, m in enumerate(methods)}
    for c, plant in enumerate(plants):
        for r, metric in enumerate(CURVE_METRICS):
            ax = axes[r][c]
            label, scale = ROW_LABELS[metric]
            for m in methods:
                pts = sorted((p for p in points if (p.controller, p.plant) == (m, plant)
                              and p.stats[metric].mean is not None), key=lambda p: p.budget)
                if not pts:
                    continue
                x = np.array([_curve_x(p) for p in pts])
                y = np.array([p.stats[metric].mean for p in pts]) * scale
                half = np.array([p.stats[metric].ci_half or 0.0 for p in pts]) * scale
                seeds = max(len(p.per_seed) for p in pts)
                ax.plot(x, y, "o-", color=colors[m], lw=1.2, ms=4,
                        label=f"{m} (n = {seeds} training seed{'s' if seeds != 1 else ''})")
                if (half > 0).any():
                    ax.fill_between(x, y - half, y + half, color=colors[m], alpha=0.2, lw=0)
            if metric == TIME_IN_TARGET:
                ax.axhline(target_frac, color="k", ls="--", lw=0.8,
                           label=f"{target_frac:g} in target")
                ax.set_ylim(-0.02, 1.02)
            else:
                ax.set_ylim(bottom=0.0)
            ax.set_xscale("log")
            ax.grid(True, which="both", lw=0.3)
            if c == 0:
                ax.set_ylabel(label)
            if r == 0:
                ax.set_title(f"plate: {plant}")
                ax.legend(fontsize=7, loc="best")
        axes[-1][c].set_xlabel("training env steps (all plates)")
    fig.suptitle("Learning curves: mean over training seeds, band = 95 % CI")
    fig.tight_layout()
    return fig


def _curve_x(p: CurvePoint) -> float:
    """A point's x: its mean training env steps (the budget without a record)."""
    s = p.stats.get("train_env_steps")
    return float(s.mean) if s is not None and s.mean is not None else float(p.budget)
