"""The figures of the plate (and of the one-axis beam): one run's ``plots/``, and several runs
overlaid (the comparison report).

Each figure function takes a list of ``(label, trajectory)`` pairs, so the same drawing serves
one run (one pair) and a comparison (one pair per group), and the plant's ``axes`` (``("x",
"y")`` on the plate, ``("x",)`` on a beam): one panel per axis. Every figure shows what the
metrics score: the error is true position - target (m), the target region the square within
the target half width on every axis (:func:`snnctl.metrics.in_target_mask`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from matplotlib.figure import Figure

from snnctl.common.figures import FIG_SIZE_IN, FIG_SIZE_TWO_IN, layout, png_bytes, save_figure
from snnctl.common.io import PathLike
from snnctl.metrics import (
    AXES,
    MetricsParams,
    constant_axes,
    error_signal_m,
    eval_window,
    run_params,
    welch_psd,
)
from snnctl.runfiles import (
    METRICS_FILE,
    PLOTS_DIR,
    TRAJECTORY_FILE,
    read_metrics_json,
    read_trajectory_csv,
)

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
COMMAND_MEAN_S = 1.0
"""The commanded-tilt figure's moving mean and band (± the moving standard deviation) span
this long, s: a command that switches every step reads as its mean and its spread."""
COMMAND_ZOOM_S = 2.0
"""The commanded-tilt figure also shows the last this-many seconds step by step, s."""

Labelled = Sequence[tuple[str, Mapping[str, np.ndarray]]]


def _time(traj: Mapping[str, np.ndarray]) -> np.ndarray:
    return np.asarray(traj["t_s"], dtype=np.float64)


def _panels(fig: Figure, n: int, sharex: bool = True) -> list[Any]:
    first = fig.add_subplot(n, 1, 1)
    return [first] + [fig.add_subplot(n, 1, k + 1, sharex=first if sharex else None)
                      for k in range(1, n)]


def _size(axes: tuple[str, ...]) -> tuple[float, float]:
    return FIG_SIZE_TWO_IN if len(axes) > 1 else FIG_SIZE_IN


def figure_trajectory(runs: Labelled, target_half_width_m: float,
                      axes: tuple[str, ...] = AXES) -> Figure:
    """The ball's path (true position) on the plate with the target square of the first run;
    on a beam, the position over time with the target band."""
    fig = Figure(figsize=FIG_SIZE_IN)
    ax = fig.add_subplot(1, 1, 1)
    w = target_half_width_m
    if len(axes) == 1:
        a = axes[0]
        for label, traj in runs:
            ax.plot(_time(traj), np.asarray(traj[f"true_{a}_m"]), lw=0.8, label=label)
        if runs:
            t0 = float(runs[0][1][f"target_{a}_m"][-1])
            ax.axhspan(t0 - w, t0 + w, color="tab:green", alpha=0.15, label="target region")
        ax.set_xlabel("t (s)")
        ax.set_ylabel(f"{a} (m)")
        ax.set_title("Ball position on the beam")
    else:
        for label, traj in runs:
            x, y = np.asarray(traj["true_x_m"]), np.asarray(traj["true_y_m"])
            line, = ax.plot(x, y, lw=0.8, label=label)
            ax.plot(x[:1], y[:1], "o", color=line.get_color(), ms=5)
        if runs:
            tx, ty = float(runs[0][1]["target_x_m"][-1]), float(runs[0][1]["target_y_m"][-1])
            ax.plot([tx - w, tx + w, tx + w, tx - w, tx - w],
                    [ty - w, ty - w, ty + w, ty + w, ty - w], "k--", lw=1,
                    label="target region")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title("Ball trajectory on the plate (o: start)")
    ax.legend(fontsize=8)
    layout(fig)
    return fig


def target_distance_m(traj: Mapping[str, np.ndarray], axes: tuple[str, ...] = AXES
                      ) -> np.ndarray:
    """(N,) the largest axis error |e| of each step, m: the ball is in the target region (a
    square, judged per axis) exactly when this is within the target half width."""
    return np.max(np.abs(error_signal_m(traj, axes)), axis=1)


def figure_distance(runs: Labelled, target_half_width_m: float,
                    axes: tuple[str, ...] = AXES) -> Figure:
    """The ball's distance to the target region's centre over time, as the target is judged:
    the largest axis error (in target when it is within the half width)."""
    fig = Figure(figsize=FIG_SIZE_IN)
    ax = fig.add_subplot(1, 1, 1)
    for label, traj in runs:
        ax.plot(_time(traj), target_distance_m(traj, axes), lw=0.8, label=label)
    ax.axhline(target_half_width_m, color="k", ls="--", lw=1,
               label="target half width (in target below)")
    what = "largest axis error" if len(axes) > 1 else f"|error {axes[0]}|"
    ax.set_xlabel("t (s)")
    ax.set_ylabel(f"{what} (m)")
    ax.set_title("Distance to target" + (" (max over axes: the target is a square)"
                                         if len(axes) > 1 else ""))
    ax.legend(fontsize=8)
    layout(fig)
    return fig


def figure_error(runs: Labelled, axes: tuple[str, ...] = AXES) -> Figure:
    """Per-axis error (true position - target) over time."""
    fig = Figure(figsize=_size(axes))
    panels = _panels(fig, len(axes))
    for label, traj in runs:
        e = error_signal_m(traj, axes)
        for k, ax in enumerate(panels):
            ax.plot(_time(traj), e[:, k], lw=0.8, label=label)
    for k, ax in enumerate(panels):
        ax.set_ylabel(f"{axes[k]}: error (m)")
        ax.grid(True, lw=0.3)
    panels[0].set_title("Position error per axis")
    panels[-1].set_xlabel("t (s)")
    panels[0].legend(fontsize=8)
    layout(fig)
    return fig


def moving_mean_std(x: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(N,) moving mean and standard deviation of ``x`` over the ``n`` samples up to and
    including each one (fewer at the start)."""
    x = np.asarray(x, dtype=np.float64)
    c1 = np.concatenate([[0.0], np.cumsum(x)])
    c2 = np.concatenate([[0.0], np.cumsum(x * x)])
    i = np.arange(1, x.shape[0] + 1)
    lo = np.maximum(i - n, 0)
    count = i - lo
    mean = (c1[i] - c1[lo]) / count
    var = np.maximum((c2[i] - c2[lo]) / count - mean ** 2, 0.0)
    return mean, np.sqrt(var)


def figure_tilt(runs: Labelled, axes: tuple[str, ...] = AXES, fs_hz: float = 50.0) -> Figure:
    """Commanded tilts per axis: over the whole run their moving mean with a band of ± the
    moving standard deviation (:data:`COMMAND_MEAN_S`), and the last :data:`COMMAND_ZOOM_S`
    seconds step by step (a command that alternates every step stays readable)."""
    fig = Figure(figsize=_size(axes))
    grid = fig.add_gridspec(len(axes), 2, width_ratios=(3, 1))
    n = max(1, int(round(COMMAND_MEAN_S * fs_hz)))
    zoom = max(1, int(round(COMMAND_ZOOM_S * fs_hz)))
    for k, a in enumerate(axes):
        whole, last = fig.add_subplot(grid[k, 0]), fig.add_subplot(grid[k, 1])
        for label, traj in runs:
            t, c = _time(traj), np.asarray(traj[f"tilt_cmd_{a}_rad"], dtype=np.float64)
            mean, std = moving_mean_std(c, n)
            line, = whole.plot(t, mean, lw=0.9, label=label)
            whole.fill_between(t, mean - std, mean + std, color=line.get_color(), alpha=0.2,
                               lw=0)
            last.step(t[-zoom:], c[-zoom:], where="post", lw=0.8, color=line.get_color())
        whole.set_ylabel(f"{a}: tilt cmd (rad)")
        whole.grid(True, lw=0.3)
        last.grid(True, lw=0.3)
        last.tick_params(labelsize=7)
        if k == 0:
            whole.set_title(f"Commanded tilts: {COMMAND_MEAN_S:g} s mean ± std", fontsize=10)
            last.set_title(f"last {COMMAND_ZOOM_S:g} s, per step", fontsize=9)
            whole.legend(fontsize=8)
        if k == len(axes) - 1:
            whole.set_xlabel("t (s)")
            last.set_xlabel("t (s)")
    fig.subplots_adjust(left=0.12, right=0.98, bottom=0.11, top=0.92, hspace=0.38,
                        wspace=0.28)
    return fig


class PlotPSD(NamedTuple):
    """The error PSD of one run for a figure."""

    f_hz: np.ndarray
    """(F,) frequencies, Hz."""
    psd: np.ndarray
    """(F, A) per-axis PSD, m^2/Hz; NaN in the column of an axis whose error is constant."""
    nperseg: int
    """The Welch segment used (shorter than the metrics' for a short run)."""
    constant_m: tuple[float | None, ...]
    """Per axis: the error's value (m) when it is constant over the evaluation window (a
    ball at rest in the friction dead zone: no spectrum, only rounding residue), else None."""


def psd_for_plot(traj: Mapping[str, np.ndarray], params: MetricsParams,
                 axes: tuple[str, ...] = AXES) -> PlotPSD:
    """Welch PSD of each axis' error over the evaluation window, for a figure.

    When the window is shorter than ``params.nperseg`` the figure uses the largest power of
    two that fits (>= 8) and says so in its title (the metrics themselves refuse such a
    signal). An axis whose error is constant over the window (the test of the metrics,
    :func:`~snnctl.metrics.constant_axes`) has no spectrum: its column is NaN and
    ``constant_m`` holds its value.
    """
    e = error_signal_m(traj, axes)
    e_w = e[eval_window(e.shape[0], params.eval_window_frac)]
    nperseg = params.nperseg
    if e_w.shape[0] < nperseg:
        nperseg = 2 ** int(math.floor(math.log2(max(e_w.shape[0], 1))))
        if nperseg < MIN_PLOT_NPERSEG:
            raise ValueError(f"evaluation window of {e_w.shape[0]} samples is too short for "
                             f"an error PSD (need >= {MIN_PLOT_NPERSEG})")
    spectra = [welch_psd(e_w[:, k], params.fs_hz, nperseg, params.window, params.overlap_frac,
                         params.detrend) for k in range(len(axes))]
    psd = np.stack([s[1] for s in spectra], axis=1)
    flat = constant_axes(e_w)
    psd[:, flat] = np.nan
    constant = tuple(float(e_w[0, k]) if flat[k] else None for k in range(len(axes)))
    return PlotPSD(spectra[0][0], psd, nperseg, constant)


def constant_note(label: str, axis: str, value_m: float | None = None) -> str:
    """The text a PSD figure shows for an axis without a spectrum."""
    where = "" if value_m is None else f" at {value_m * M_TO_MM:+.2f} mm"
    return (f"{label}: {axis} error constant{where} over the evaluation window "
            f"(ball at rest): no spectrum")


def figure_psd(spectra: Sequence[tuple[str, np.ndarray, np.ndarray]], cutoff_hz: float,
               note: str = "", axis_notes: Sequence[Sequence[str]] = ((), ()),
               axes: tuple[str, ...] = AXES) -> Figure:
    """Per-axis error PSD, log-log, all entries overlaid, cut-off f_c marked.

    ``spectra``: ``(label, f_hz (F,), psd (F, A))``; the DC bin is not drawn, nor a NaN
    column (an axis without a spectrum: ``axis_notes[k]`` says why, written on the axis).
    The y axis spans at most :data:`PSD_DYNAMIC_RANGE` below the largest value.
    """
    fig = Figure(figsize=_size(axes))
    panels = _panels(fig, len(axes))
    for k, ax in enumerate(panels):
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
        ax.set_ylabel(f"{axes[k]}: PSD (m$^2$/Hz)")
        ax.grid(True, which="both", lw=0.3)
        ax.legend(fontsize=8, loc="upper right")
    panels[0].set_title("Error power spectral density (Welch)" + (f" {note}" if note else ""))
    panels[-1].set_xlabel("f (Hz)")
    layout(fig)
    return fig


def overlay_figures(runs: Labelled, spectra: Sequence[tuple[str, np.ndarray, np.ndarray]],
                    params: MetricsParams, psd_note: str = "",
                    axis_notes: Sequence[Sequence[str]] = ((), ()),
                    axes: tuple[str, ...] = AXES) -> tuple[Figure, ...]:
    """The five figures of :data:`FIGURE_FILES` (see :func:`write_overlay_figures`)."""
    return (figure_trajectory(runs, params.target_half_width_m, axes),
            figure_distance(runs, params.target_half_width_m, axes),
            figure_error(runs, axes), figure_tilt(runs, axes, params.fs_hz),
            figure_psd(spectra, params.cutoff_hz, psd_note, axis_notes, axes))


def write_overlay_figures(out_dir: PathLike, runs: Labelled,
                          spectra: Sequence[tuple[str, np.ndarray, np.ndarray]],
                          params: MetricsParams, psd_note: str = "",
                          axis_notes: Sequence[Sequence[str]] = ((), ()),
                          axes: tuple[str, ...] = AXES) -> list[Path]:
    """Write the five figures of :data:`FIGURE_FILES` into ``out_dir``; returns their paths.

    ``runs`` feed the time-domain figures, ``spectra`` and ``axis_notes`` the PSD figure
    (see :func:`figure_psd`); ``params`` gives the target half width, the sample rate and
    the cut-off.
    """
    out = Path(out_dir)
    figures = overlay_figures(runs, spectra, params, psd_note, axis_notes, axes)
    return [save_figure(fig, out / name) for fig, name in zip(figures, FIGURE_FILES)]


WARM_UP_STEPS = 5000
"""Length of :func:`warm_up`'s made-up run (a default run's)."""
WARM_UP_DECAY_S = 5.0
"""Time constant of its made-up ball's decaying oscillation, s."""
WARM_UP_AMPLITUDE_M = 0.05
"""Its initial amplitude, m."""
WARM_UP_FREQ_HZ = 0.5
"""Its frequency, Hz."""


def warm_up(params: MetricsParams | None = None, axes: tuple[str, ...] = AXES) -> None:
    """Draw a run's five figures, in memory (nothing is written), for a made-up run: a ball in
    a decaying oscillation. The first figures of a process cost about twice the next (fonts,
    text layouts, the mathtext parser: all cached); the plot worker pays that while the run
    steps."""
    p = params or MetricsParams()
    t = (np.arange(WARM_UP_STEPS) + 1) / p.fs_hz
    wave = WARM_UP_AMPLITUDE_M * np.exp(-t / WARM_UP_DECAY_S)
    traj: dict[str, np.ndarray] = {"step": np.arange(WARM_UP_STEPS, dtype=np.float64),
                                   "t_s": t}
    for k, a in enumerate(axes):
        phase = 2 * np.pi * WARM_UP_FREQ_HZ * t + k * np.pi / 2
        traj[f"true_{a}_m"] = wave * np.cos(phase)
        traj[f"target_{a}_m"] = np.zeros(WARM_UP_STEPS)
        traj[f"tilt_cmd_{a}_rad"] = -traj[f"true_{a}_m"]
    psd = psd_for_plot(traj, p, axes)
    for fig in overlay_figures([("warm-up", traj)], [("warm-up", psd.f_hz, psd.psd)], p,
                               axes=axes):
        png_bytes(fig)


def plot_run(run_dir: PathLike, params: Mapping[str, object] | None = None,
             label: str | None = None, axes: tuple[str, ...] = AXES) -> list[Path]:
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
    psd = psd_for_plot(traj, evaluation, axes)
    note = "" if psd.nperseg == evaluation.nperseg else \
        f"(nperseg={psd.nperseg}: run shorter than {evaluation.nperseg})"
    axis_notes = [[constant_note(label, axes[k], v)] if v is not None else [] for k, v in
                  enumerate(psd.constant_m)]
    return write_overlay_figures(run / PLOTS_DIR, [(label, traj)],
                                 [(label, psd.f_hz, psd.psd)], evaluation, note, axis_notes,
                                 axes)


class ComparedGroup(NamedTuple):
    """One group of a comparison, as its figures need it."""

    label: str
    representative: tuple[str, Mapping[str, np.ndarray]]
    """(label, trajectory) of the run drawn in the time-domain figures."""
    runs: Sequence[tuple[Path, Mapping[str, np.ndarray], Mapping[str, Any]]]
    """(folder, trajectory, metrics) of every averaged run (their mean PSD is drawn)."""


def comparison_figures(out: Path, groups: Sequence[ComparedGroup],
                       axes: tuple[str, ...] = AXES) -> tuple[list[Path], list[str]]:
    """The comparison's overlay figures (a representative run per group, and each group's
    mean PSD) written into ``out``, and notes on what could not be drawn or averaged."""
    notes: list[str] = []
    if not groups:
        return [], notes
    spectra: list[tuple[str, np.ndarray, np.ndarray]] = []
    axis_notes: tuple[list[str], ...] = tuple([] for _ in axes)
    for g in groups:
        params = run_params(g.runs[0][2])
        psds, f_ref = [], None
        for path, traj, metrics in g.runs:
            try:
                psd = psd_for_plot(traj, run_params(metrics), axes)
            except ValueError as exc:
                notes.append(f"PSD of {path} not drawn: {exc}")
                continue
            if f_ref is None:
                f_ref = psd.f_hz
            if psd.f_hz.shape != f_ref.shape or not np.allclose(psd.f_hz, f_ref):
                notes.append(f"PSD of {path} not averaged into {g.label}: different "
                             f"frequency grid (nperseg {psd.nperseg})")
                continue
            if psd.nperseg != params.nperseg:
                notes.append(f"PSD of {path} uses nperseg={psd.nperseg} (run shorter than "
                             f"{params.nperseg})")
            psds.append(psd.psd)
        if not psds or f_ref is None:             # (f_ref is set with the first PSD)
            continue
        stack = np.stack(psds)                       # (runs, F, A); NaN: a constant axis
        with_spectrum = np.isfinite(stack).all(axis=1)  # (runs, A)
        mean = np.full(stack.shape[1:], np.nan)
        for k, a in enumerate(axes):
            if with_spectrum[:, k].any():
                mean[:, k] = stack[with_spectrum[:, k], :, k].mean(axis=0)
            flat = int((~with_spectrum[:, k]).sum())
            if flat:
                axis_notes[k].append(
                    f"{g.label}: {a} error constant (ball at rest, no spectrum) in "
                    f"{flat} of {len(psds)} run(s)" + ("; mean of the others" if flat <
                                                         len(psds) else ""))
        spectra.append((f"{g.label} (mean of {len(psds)})", f_ref, mean))
    params = run_params(groups[0].runs[0][2])
    runs = [g.representative for g in groups]
    return write_overlay_figures(out, runs, spectra, params, axis_notes=axis_notes,
                                 axes=axes), notes
