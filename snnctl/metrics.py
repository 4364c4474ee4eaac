"""The evaluation metrics (the documentation's "Metrics" page) as pure functions.

Every function takes every parameter explicitly (sampling rate, Welch segment length, window,
overlap, detrending, cut-off, evaluation window, hold time, target half width): nothing relies
on a library default. :class:`MetricsParams` bundles them, validated, and
:func:`compute_metrics` scores one run's trajectory with them.

Which position the metrics use: the ball's **true** position (``true_x_m``, ``true_y_m`` of the
trajectory), not the noisy, quantised measurement the controller saw (``x_m``, ``y_m``). The
error signal is ``e_k(t) = true_k(t) - target_k(t)``, k in {x, y}, in metres, one sample per
control step (sampling rate ``fs_hz`` = 1 / control period).

Shapes: signals are 1-D ``(N,)`` per axis, or ``(N, A)`` (A axes: x then y on the plate,
x alone on a ball-and-beam) where stated; time is the first dimension.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Final

import numpy as np

WINDOWS = ("hann",)
"""Welch windows allowed (the spec's Hann window; others would change the answer)."""
DETRENDS = ("constant", "linear")
"""Welch per-segment detrending allowed (scipy names)."""
LATENCY_PERCENTILE_METHOD: Final = "linear"
"""``numpy.percentile`` interpolation used for the decision latency percentiles."""
DB_PER_BEL = 10.0
"""dB per unit of log10 power: the decay slope d(log10 P)/d(log10 f) times this is dB/decade."""

META_KEYS = ("seed", "controller", "mode", "completed")
"""Keys :func:`compute_metrics` requires in ``meta`` (any other meta keys are copied too)."""

REQUIRED_PERCENTILES = (50.0, 99.0)
"""Latency percentiles every ``metrics.json`` has (``decision_us_p50``, ``decision_us_p99``)."""
AXES = ("x", "y")
"""The plate's axes, in the order of an ``(N, 2)`` signal's columns."""


def required_metric_keys(axes: tuple[str, ...] = AXES) -> tuple[str, ...]:
    """The keys every ``metrics.json`` of a plant with these ``axes`` has."""
    per_axis = [f"std_error_{a}_m" for a in axes] + ["rms_radial_error_m"]
    per_axis += [f"hf_power_ratio_{a}" for a in axes]
    per_axis += [f"spectral_decay_{a}_db_dec" for a in axes]
    return (*per_axis, "time_to_target_s", "time_in_target_frac", "control_effort_rms_rad",
            "decision_us_p50", "decision_us_p99", "steps", "seed", "controller", "mode",
            "completed")


REQUIRED_METRIC_KEYS = required_metric_keys()
"""Keys every ``metrics.json`` of a plate run has."""

HIGHER_IS_BETTER = ("time_in_target_frac",)
"""Metrics where a higher value is better (for every other one, lower is better or the
comparison only orders the groups)."""

REFLEX_GRACE_STEPS = 1000
"""Control steps at the start of a run after which a protective reflex's overrides are
counted in ``reflex_override_frac`` (the first steps of an online run are its learning's
start, when the reflex is expected to act)."""

NON_METRIC_KEYS = ("steps", "seed", "controller", "mode", "completed", "params",
                   "eval_start_step", "eval_steps", "position_source", "error", "env_steps",
                   "wall_s", "compile_s", "backend", "stop_reason", "plant_kind")
"""Keys of a metrics dict that describe the run rather than score it (not averaged)."""



def trajectory_inputs(axes: tuple[str, ...] = AXES) -> tuple[str, ...]:
    """Trajectory columns :func:`compute_metrics` reads for these ``axes``."""
    return (*(f"true_{a}_m" for a in axes), *(f"target_{a}_m" for a in axes),
            *(f"tilt_cmd_{a}_rad" for a in axes), "decision_us")


TRAJECTORY_INPUTS = trajectory_inputs()
"""Trajectory columns :func:`compute_metrics` reads for the plate."""


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


@dataclass(frozen=True)
class MetricsParams:
    """Every parameter of the evaluation (see ``docs/reference/metrics.md``).

    The defaults are the spec's; ``fs_hz`` must equal 1 / ``control_period_s`` of the run and
    ``target_half_width_m`` the run's ``d_target_m`` (use :meth:`for_run`).
    """

    fs_hz: float = 50.0
    """Sampling rate of the error signal = control rate, Hz."""
    nperseg: int = 512
    """Welch segment length in samples; the evaluation window must be at least this long."""
    window: str = "hann"
    """Welch window (one of :data:`WINDOWS`)."""
    overlap_frac: float = 0.5
    """Welch segment overlap as a fraction of ``nperseg``, in [0, 1)."""
    detrend: str = "constant"
    """Welch per-segment detrending (one of :data:`DETRENDS`)."""
    cutoff_hz: float = 1.0
    """Cut-off f_c of the HF power ratio (and centre of the decay band), Hz."""
    extra_cutoffs_hz: tuple[float, ...] = (0.5, 2.0)
    """Further cut-offs at which the HF power ratio is reported, Hz."""
    decay_band_hz: tuple[float, float] = (0.5, 2.0)
    """Band (low, high) over which the spectral decay slope is fitted, Hz (inclusive)."""
    eval_window_frac: float = 0.5
    """Evaluation window: the last this fraction of the run's steps, in (0, 1]."""
    hold_s: float = 1.0
    """Time to target: the ball must stay in the target region at least this long, s."""
    target_half_width_m: float = 0.01
    """Half width of the square target region (|e_x| and |e_y| <= this), m."""
    latency_percentiles: tuple[float, ...] = (50.0, 99.0)
    """Decision latency percentiles reported (``decision_us_p50``, ``decision_us_p99``)."""

    def __post_init__(self) -> None:
        for name in ("extra_cutoffs_hz", "decay_band_hz", "latency_percentiles"):
            value = getattr(self, name)
            try:
                items = tuple(float(v) for v in value)
            except (TypeError, ValueError):
                raise ValueError(f"{name}={value!r} must be a sequence of numbers") from None
            object.__setattr__(self, name, items)
        for name in ("fs_hz", "overlap_frac", "cutoff_hz", "eval_window_frac", "hold_s",
                     "target_half_width_m"):
            value = getattr(self, name)
            if not _is_number(value):
                raise ValueError(f"{name}={value!r} must be a finite number")
            object.__setattr__(self, name, float(value))
        if not isinstance(self.nperseg, int) or isinstance(self.nperseg, bool) \
                or self.nperseg < 2:
            raise ValueError(f"nperseg={self.nperseg!r} must be an integer >= 2")
        if self.fs_hz <= 0:
            raise ValueError(f"fs_hz={self.fs_hz!r} must be > 0")
        nyquist = self.fs_hz / 2
        if self.window not in WINDOWS:
            raise ValueError(f"window={self.window!r} is not allowed; allowed: {WINDOWS}")
        if self.detrend not in DETRENDS:
            raise ValueError(f"detrend={self.detrend!r} is not allowed; allowed: {DETRENDS}")
        if not 0 <= self.overlap_frac < 1:
            raise ValueError(f"overlap_frac={self.overlap_frac!r} must be in [0, 1)")
        for fc in (self.cutoff_hz,) + self.extra_cutoffs_hz:
            if not (math.isfinite(fc) and 0 < fc < nyquist):
                raise ValueError(f"cut-off {fc!r} Hz (cutoff_hz / extra_cutoffs_hz) must be in "
                                 f"(0, fs_hz/2 = {nyquist!r})")
        if len(self.decay_band_hz) != 2:
            raise ValueError(f"decay_band_hz={self.decay_band_hz!r} must be a pair (low, high)")
        lo, hi = self.decay_band_hz
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi <= nyquist):
            raise ValueError(f"decay_band_hz={self.decay_band_hz!r} must satisfy "
                             f"0 < low < high <= fs_hz/2 = {nyquist!r}")
        if not 0 < self.eval_window_frac <= 1:
            raise ValueError(f"eval_window_frac={self.eval_window_frac!r} must be in (0, 1]")
        if self.hold_s < 0:
            raise ValueError(f"hold_s={self.hold_s!r} must be >= 0")
        if self.target_half_width_m <= 0:
            raise ValueError(f"target_half_width_m={self.target_half_width_m!r} must be > 0")
        for q in self.latency_percentiles:
            if not (math.isfinite(q) and 0 <= q <= 100):
                raise ValueError(f"latency_percentiles={self.latency_percentiles!r}: each must "
                                 f"be in [0, 100]")
        missing = [q for q in REQUIRED_PERCENTILES if q not in self.latency_percentiles]
        if missing:
            raise ValueError(f"latency_percentiles={list(self.latency_percentiles)!r} must "
                             f"include {list(REQUIRED_PERCENTILES)} (every metrics.json has "
                             f"decision_us_p50 and _p99); add others beside them")

    @property
    def noverlap(self) -> int:
        """Welch overlap in samples: ``floor(overlap_frac * nperseg)``."""
        return int(math.floor(self.overlap_frac * self.nperseg))

    @classmethod
    def for_run(cls, control_period_s: float, d_target_m: float, **changes: Any
                ) -> MetricsParams:
        """Parameters matching a run's control period (s) and target half width (m)."""
        if not _is_number(control_period_s) or control_period_s <= 0:
            raise ValueError(f"control_period_s={control_period_s!r} must be a number > 0")
        return cls(fs_hz=1.0 / control_period_s, target_half_width_m=d_target_m, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict of every field (tuples become lists)."""
        return {f.name: (list(v) if isinstance(v, tuple) else v)
                for f in dataclasses.fields(self) for v in (getattr(self, f.name),)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> MetricsParams:
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError``."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown MetricsParams field(s) {unknown}; allowed: {sorted(names)}")
        fields: dict[str, Any] = {k: (tuple(v) if isinstance(v, list) else v)
                                  for k, v in d.items()}
        return cls(**fields)


# ----------------------------------------------------------------------------------------
# windows and errors
def eval_window(n_steps: int, eval_window_frac: float) -> slice:
    """The evaluation window: the last ``round(eval_window_frac * n_steps)`` steps (>= 1)."""
    if not isinstance(n_steps, (int, np.integer)) or n_steps < 1:
        raise ValueError(f"n_steps={n_steps!r} must be an integer >= 1")
    if not 0 < eval_window_frac <= 1:
        raise ValueError(f"eval_window_frac={eval_window_frac!r} must be in (0, 1]")
    n_eval = max(1, int(round(eval_window_frac * n_steps)))
    return slice(int(n_steps) - n_eval, int(n_steps))


def _as_1d(name: str, x: Any) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 1:
        raise ValueError(f"{name} must be 1-D (N,); got shape {a.shape}")
    if a.size == 0:
        raise ValueError(f"{name} is empty; need at least one sample")
    return a


def _as_na(name: str, x: Any) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] not in (1, 2) or a.shape[0] == 0:
        raise ValueError(f"{name} must have shape (N, A) with N >= 1 and A (axes) 1 or 2; "
                         f"got {a.shape}")
    return a


def error_std_m(error_m: np.ndarray) -> np.ndarray:
    """Population standard deviation (ddof 0) of the error ``(N, A)`` per axis -> ``(A,)``, m."""
    e = _as_na("error_m", error_m)
    return e.std(axis=0, ddof=0)


def rms_error_m(error_m: np.ndarray) -> np.ndarray:
    """Root mean square of each column of ``error_m`` (N, A), m (A,): the mean is kept, so it
    is at least the standard deviation (:func:`error_std_m`)."""
    return np.sqrt(np.mean(np.asarray(error_m, dtype=np.float64) ** 2, axis=0))


def reflex_overrides(traj: Mapping[str, np.ndarray], axes: tuple[str, ...] = AXES,
                     grace_steps: int = REFLEX_GRACE_STEPS) -> dict[str, Any]:
    """How often a protective reflex overrode the networks, from the trajectory's
    ``reflex_<axis>`` columns (0/1 per control step): ``reflex_overrides``, the overridden
    (step, axis) pairs of the whole run; ``reflex_override_frac``, their fraction of the
    (step, axis) pairs after the first ``grace_steps`` steps (None when the run is not longer).
    """
    r = np.stack([np.asarray(traj[f"reflex_{a}"], dtype=np.float64) != 0 for a in axes], 1)
    late = r[grace_steps:]
    return {"reflex_overrides": int(r.sum()),
            "reflex_override_frac": float(late.mean()) if late.size else None}


def radial_error_m(error_m: np.ndarray) -> np.ndarray:
    """Distance to the target for errors ``(N, A)`` -> ``(N,)``, m: ``sqrt(e_x^2 + e_y^2)``
    on the plate, ``|e_x|`` on one axis."""
    e = _as_na("error_m", error_m)
    return np.hypot(e[:, 0], e[:, 1]) if e.shape[1] == 2 else np.abs(e[:, 0])


def radial_error_stats_m(error_m: np.ndarray) -> tuple[float, float]:
    """(mean, RMS) of the radial error of errors ``(N, A)``, m."""
    r = radial_error_m(error_m)
    return float(r.mean()), float(np.sqrt(np.mean(r ** 2)))


# ----------------------------------------------------------------------------------------
# spectra
def constant_axes(error_m: np.ndarray) -> np.ndarray:
    """(A,) bool: the error ``(N, A)`` of that axis is exactly constant (a ball resting in
    the friction dead zone, no noise). Such a signal has no spectrum: detrending leaves only
    rounding residue (around 1e-69 m^2/Hz), whose HF ratio or decay would mean nothing."""
    e = _as_na("error_m", error_m)
    return np.ptp(e, axis=0) == 0


def welch_psd(x: np.ndarray, fs_hz: float, nperseg: int, window: str, overlap_frac: float,
              detrend: str) -> tuple[np.ndarray, np.ndarray]:
    """One-sided Welch power spectral density of a 1-D signal.

    Args:
        x: signal ``(N,)`` (e.g. metres); N must be >= ``nperseg``.
        fs_hz: sampling rate, Hz. nperseg: segment length, samples. window: window name.
        overlap_frac: overlap as a fraction of ``nperseg``. detrend: per-segment detrending.
    Returns:
        ``(f_hz (nperseg//2+1,), psd (same))``, psd in x-units^2 / Hz (density scaling).
    Raises:
        ValueError: if the signal is shorter than ``nperseg`` (scipy would silently shrink
        the segment and change the frequency resolution).
    """
    from scipy import signal as sps  # (imported when used: it costs ~1 s at start-up)

    a = _as_1d("x", x)
    if not isinstance(nperseg, (int, np.integer)) or nperseg < 2:
        raise ValueError(f"nperseg={nperseg!r} must be an integer >= 2")
    if a.size < nperseg:
        raise ValueError(f"signal too short for the Welch segment length: {a.size} samples < "
                         f"nperseg={nperseg}; run longer, enlarge the evaluation window "
                         f"(eval_window_frac) or choose a smaller nperseg")
    if not np.all(np.isfinite(a)):
        raise ValueError("x contains non-finite values; the PSD is undefined")
    if window not in WINDOWS:
        raise ValueError(f"window={window!r} is not allowed; allowed: {WINDOWS}")
    if detrend not in DETRENDS:
        raise ValueError(f"detrend={detrend!r} is not allowed; allowed: {DETRENDS}")
    if not 0 <= overlap_frac < 1:
        raise ValueError(f"overlap_frac={overlap_frac!r} must be in [0, 1)")
    if not fs_hz > 0:
        raise ValueError(f"fs_hz={fs_hz!r} must be > 0")
    noverlap = int(math.floor(overlap_frac * nperseg))
    f, p = sps.welch(a, fs=float(fs_hz), window=window, nperseg=int(nperseg),
                     noverlap=noverlap, nfft=int(nperseg), detrend=detrend,
                     return_onesided=True, scaling="density", average="mean")
    return f, p


def _check_psd(f_hz: np.ndarray, psd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    f = np.asarray(f_hz, dtype=np.float64)
    p = np.asarray(psd, dtype=np.float64)
    if f.ndim != 1 or f.shape != p.shape or f.size < 2:
        raise ValueError(f"f_hz and psd must be 1-D of the same length >= 2; got {f.shape}, "
                         f"{p.shape}")
    return f, p


def band_power(f_hz: np.ndarray, psd: np.ndarray, low_hz: float, high_hz: float) -> float:
    """Power in ``low_hz <= f <= high_hz`` of a uniformly binned PSD: sum(P) * df (x-units^2)."""
    f, p = _check_psd(f_hz, psd)
    df = f[1] - f[0]
    sel = (f >= low_hz) & (f <= high_hz)
    return float(p[sel].sum() * df)


def hf_power_ratio(f_hz: np.ndarray, psd: np.ndarray, cutoff_hz: float) -> float:
    """High-frequency power ratio ``sum_{f >= f_c} P / sum_{f > 0} P`` (DC bin excluded).

    The bins are uniform, so the bin width cancels. NaN when the signal has no power above DC
    (a constant signal).
    """
    f, p = _check_psd(f_hz, psd)
    if not cutoff_hz > 0:
        raise ValueError(f"cutoff_hz={cutoff_hz!r} must be > 0")
    total = float(p[f > 0].sum())
    if total <= 0:
        return float("nan")
    return float(p[f >= cutoff_hz].sum()) / total


def spectral_decay_db_per_decade(f_hz: np.ndarray, psd: np.ndarray,
                                 band_hz: tuple[float, float]) -> float:
    """Least-squares slope of 10*log10(P) against log10(f) over ``band_hz`` (inclusive).

    Returns dB per decade (negative when the power falls with frequency); NaN when a bin in the
    band has zero power. Raises ``ValueError`` when the band holds fewer than 2 bins.
    """
    f, p = _check_psd(f_hz, psd)
    lo, hi = float(band_hz[0]), float(band_hz[1])
    if not 0 < lo < hi:
        raise ValueError(f"band_hz={band_hz!r} must satisfy 0 < low < high")
    sel = (f >= lo) & (f <= hi)
    if sel.sum() < 2:
        raise ValueError(f"decay band {band_hz!r} Hz holds {int(sel.sum())} PSD bin(s) (bin "
                         f"width {f[1] - f[0]:.4g} Hz); need >= 2: widen the band or raise "
                         f"nperseg")
    if np.any(p[sel] <= 0):
        return float("nan")
    slope = np.polyfit(np.log10(f[sel]), np.log10(p[sel]), 1)[0]
    return float(DB_PER_BEL * slope)


# ----------------------------------------------------------------------------------------
# target, effort, latency
def in_target_mask(error_m: np.ndarray, target_half_width_m: float) -> np.ndarray:
    """(N,) bool: every axis of the error ``(N, A)`` within +-``target_half_width_m`` (the
    target region is a square on the plate, judged per axis)."""
    e = _as_na("error_m", error_m)
    if not target_half_width_m > 0:
        raise ValueError(f"target_half_width_m={target_half_width_m!r} must be > 0")
    return np.all(np.abs(e) <= target_half_width_m, axis=1)


def time_to_target_s(in_target: np.ndarray, t_s: np.ndarray, hold_s: float, fs_hz: float
                     ) -> float | None:
    """First time the ball enters the target and stays there for at least ``hold_s``.

    A run of consecutive in-target samples starting at index i counts once it is at least
    ``ceil(hold_s * fs_hz)`` samples long (each sample stands for one control period; at least
    1 sample); a run cut off by the end of the trajectory before that does not count.

    Args:
        in_target: ``(N,)`` bool per control step. t_s: ``(N,)`` time of each step, s.
        hold_s: hold time, s. fs_hz: control rate, Hz.
    Returns:
        ``t_s[i]`` of the first qualifying run (s), or ``None`` if the target is never held.
    """
    m = np.asarray(in_target, dtype=bool)
    t = _as_1d("t_s", t_s)
    if m.ndim != 1 or m.shape != t.shape:
        raise ValueError(f"in_target and t_s must be 1-D of the same length; got {m.shape}, "
                         f"{t.shape}")
    if hold_s < 0 or not fs_hz > 0:
        raise ValueError(f"need hold_s >= 0 and fs_hz > 0; got hold_s={hold_s!r}, "
                         f"fs_hz={fs_hz!r}")
    need = max(1, int(math.ceil(hold_s * fs_hz - 1e-9)))
    run_start = None
    for i, inside in enumerate(m):
        if inside:
            if run_start is None:
                run_start = i
            if i - run_start + 1 >= need:
                return float(t[run_start])
        else:
            run_start = None
    return None


def time_in_target_frac(in_target: np.ndarray) -> float:
    """Fraction of samples of ``in_target`` ``(N,)`` that are True."""
    m = np.asarray(in_target, dtype=bool)
    if m.ndim != 1 or m.size == 0:
        raise ValueError(f"in_target must be 1-D and non-empty; got shape {m.shape}")
    return float(m.mean())


def control_effort_rad(tilt_cmd_rad: np.ndarray, axes: tuple[str, ...] = AXES
                       ) -> dict[str, float]:
    """RMS of the commanded tilt ``(N, A)`` and of its step-to-step change, rad.

    Returns ``rms`` (over every axis and step), ``rms_<axis>`` per axis of ``axes``, and
    ``change_rms`` (of ``cmd[k+1] - cmd[k]`` over every axis; 0 when N == 1).
    """
    c = _as_na("tilt_cmd_rad", tilt_cmd_rad)
    if c.shape[1] != len(axes):
        raise ValueError(f"tilt_cmd_rad has {c.shape[1]} axes; axes={axes!r}")
    d = np.diff(c, axis=0)
    out = {"rms": float(np.sqrt(np.mean(c ** 2)))}
    out.update({f"rms_{a}": float(np.sqrt(np.mean(c[:, k] ** 2))) for k, a in enumerate(axes)})
    out["change_rms"] = float(np.sqrt(np.mean(d ** 2))) if d.shape[0] else 0.0
    return out


def latency_stats_us(decision_us: np.ndarray, percentiles: tuple[float, ...]
                     ) -> dict[str, float]:
    """Percentiles (linear interpolation) and max of decision latencies ``(N,)``, µs.

    Keys ``p<q>`` (``p50``, ``p99``, ``p99.9`` -> ``p99p9``) and ``max``. Non-finite samples
    (steps without a timed decision) are ignored; all NaN gives NaN values.
    """
    d = np.asarray(decision_us, dtype=np.float64).ravel()
    d = d[np.isfinite(d)]
    out: dict[str, float] = {}
    for q in percentiles:
        key = "p" + _num_tag(q)
        out[key] = float(np.percentile(d, q, method=LATENCY_PERCENTILE_METHOD)) if d.size \
            else float("nan")
    out["max"] = float(d.max()) if d.size else float("nan")
    return out


def _num_tag(x: float) -> str:
    """Dot-free tag of a number for key names: 0.5 -> '0p5', 2.0 -> '2', 99.9 -> '99p9'."""
    return f"{float(x):g}".replace(".", "p")


def hf_key(axis: str, cutoff_hz: float) -> str:
    """Metrics key of an extra-cut-off HF ratio, e.g. ``hf_power_ratio_x_0p5hz``."""
    return f"hf_power_ratio_{axis}_{_num_tag(cutoff_hz)}hz"


# ----------------------------------------------------------------------------------------
def error_signal_m(traj: Mapping[str, np.ndarray], axes: tuple[str, ...] = AXES
                   ) -> np.ndarray:
    """The error ``(N, A)`` = true position - target of each of ``axes``, m, from trajectory
    columns."""
    missing = [c for a in axes for c in (f"true_{a}_m", f"target_{a}_m") if c not in traj]
    if missing:
        raise ValueError(f"trajectory lacks column(s) {missing} needed for the error signal")
    return np.stack([np.asarray(traj[f"true_{a}_m"], dtype=np.float64)
                     - np.asarray(traj[f"target_{a}_m"], dtype=np.float64) for a in axes],
                    axis=1)


def run_clock_s(n_steps: int, fs_hz: float) -> np.ndarray:
    """Time since the run started of each of ``n_steps`` rows, s: ``(k + 1) / fs_hz``.

    Row k is logged after the (k+1)-th control step: the plate's ``t_s`` column (monotonic
    over a whole run, across its episodes).
    """
    return (np.arange(int(n_steps), dtype=np.float64) + 1.0) / float(fs_hz)


def _json_number(x: float | None) -> float | None:
    """A float, or None for NaN/inf/None (metrics.json never holds NaN)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def incomplete_metrics(meta: Mapping[str, Any], steps: int, reason: str,
                       required: tuple[str, ...] = REQUIRED_METRIC_KEYS) -> dict[str, Any]:
    """A ``metrics.json`` body for a run that could not be scored (e.g. the ball fell before
    the evaluation window was long enough): every required metric ``None``,
    ``completed: False`` and ``error: reason``; the comparison lists such runs, never
    averages them."""
    missing_meta = [k for k in META_KEYS if k not in meta]
    if missing_meta:
        raise ValueError(f"meta lacks key(s) {missing_meta}; required: {list(META_KEYS)}")
    out: dict[str, Any] = {k: None for k in required}
    out.update(meta)
    out["steps"] = int(steps)
    out["completed"] = False
    out["error"] = str(reason)
    return out


def compute_metrics(traj: Mapping[str, np.ndarray], params: MetricsParams, *,
                    meta: Mapping[str, Any], axes: tuple[str, ...] = AXES) -> dict[str, Any]:
    """Every metric of the evaluation (docs: "Metrics") for one run.

    Args:
        traj: trajectory columns (see :mod:`snnctl.runfiles`), each ``(N,)``; reads
            :func:`trajectory_inputs` of ``axes``. The error is true position - target.
        params: the evaluation parameters (recorded under ``"params"``).
        meta: run description, must hold :data:`META_KEYS` (``seed``, ``controller``,
            ``mode``, ``completed``); every meta key is copied into the result.
        axes: the controlled axes (``("x", "y")`` on the plate, ``("x",)`` on a beam): the
            per-axis metrics are those of these axes.
    Returns:
        JSON-able dict. Over the evaluation window (the last ``eval_window_frac`` of the
        steps): ``std_error_{x,y}_m``, ``rms_error_{x,y}_m``, ``mean_radial_error_m``,
        ``rms_radial_error_m``,
        ``hf_power_ratio_{x,y}`` (at ``cutoff_hz``) and ``hf_power_ratio_{x,y}_<fc>hz`` (at
        each extra cut-off), ``spectral_decay_{x,y}_db_dec``, ``time_in_target_frac``,
        ``control_effort_rms_rad`` (and ``_x``/``_y``), ``control_effort_change_rms_rad``.
        With a protective reflex's columns (``reflex_{x,y}``): ``reflex_overrides`` and
        ``reflex_override_frac`` (:func:`reflex_overrides`).
        Over the whole run: ``time_to_target_s`` on the run clock (:func:`run_clock_s`;
        ``None`` when the target is never held for ``hold_s``), ``decision_us_p50``/``_p99``/
        ``_max``. Plus ``steps``,
        ``eval_start_step``, ``eval_steps``, ``position_source`` ("true") and the meta keys.
        Undefined values are ``None``, never NaN: the HF ratios and the decay of an axis
        whose error is exactly constant over the window (no spectrum), latencies without any
        timed decision, ``time_to_target_s`` when never held.
    Raises:
        ValueError: missing columns/meta keys, unequal column lengths, or an evaluation
        window shorter than ``params.nperseg``.
    """
    missing_meta = [k for k in META_KEYS if k not in meta]
    if missing_meta:
        raise ValueError(f"meta lacks key(s) {missing_meta}; required: {list(META_KEYS)}")
    inputs = trajectory_inputs(axes)
    missing = [c for c in inputs if c not in traj]
    if missing:
        raise ValueError(f"trajectory lacks column(s) {missing}; required: {list(inputs)}")
    lengths = {c: int(np.asarray(traj[c]).shape[0]) for c in inputs}
    n = lengths[inputs[0]]
    if len(set(lengths.values())) != 1:
        raise ValueError(f"trajectory columns have unequal lengths: {lengths}")
    if n < 1:
        raise ValueError("trajectory is empty; nothing to evaluate")
    p = params
    err = error_signal_m(traj, axes)
    if not np.all(np.isfinite(err)):
        raise ValueError("the error signal contains non-finite values")
    win = eval_window(n, p.eval_window_frac)
    e_w = err[win]
    n_eval = e_w.shape[0]
    if n_eval < p.nperseg:
        raise ValueError(f"evaluation window too short for the Welch segment length: "
                         f"{n_eval} steps (last {p.eval_window_frac:g} of {n}) < nperseg="
                         f"{p.nperseg}; run at least {math.ceil(p.nperseg / p.eval_window_frac)}"
                         f" steps or lower nperseg")
    out: dict[str, Any] = {}
    std = error_std_m(e_w)
    for k, axis in enumerate(axes):
        out[f"std_error_{axis}_m"] = float(std[k])
    rms = rms_error_m(e_w)
    for k, axis in enumerate(axes):
        out[f"rms_error_{axis}_m"] = float(rms[k])
    out["mean_radial_error_m"], out["rms_radial_error_m"] = radial_error_stats_m(e_w)
    flat_axes = constant_axes(e_w)
    for k, axis in enumerate(axes):
        f, psd = welch_psd(e_w[:, k], p.fs_hz, p.nperseg, p.window, p.overlap_frac, p.detrend)
        flat = bool(flat_axes[k])
        hf = {fc: None if flat else _json_number(hf_power_ratio(f, psd, fc))
              for fc in (p.cutoff_hz,) + p.extra_cutoffs_hz}
        out[f"hf_power_ratio_{axis}"] = hf[p.cutoff_hz]
        for fc in p.extra_cutoffs_hz:
            out[hf_key(axis, fc)] = hf[fc]
        out[f"spectral_decay_{axis}_db_dec"] = None if flat else _json_number(
            spectral_decay_db_per_decade(f, psd, p.decay_band_hz))
    inside = in_target_mask(err, p.target_half_width_m)
    out["time_to_target_s"] = time_to_target_s(inside, run_clock_s(n, p.fs_hz), p.hold_s,
                                               p.fs_hz)
    out["time_in_target_frac"] = time_in_target_frac(inside[win])
    cmd = np.stack([np.asarray(traj[f"tilt_cmd_{a}_rad"], dtype=np.float64) for a in axes],
                   axis=1)[win]
    eff = control_effort_rad(cmd, axes)
    out["control_effort_rms_rad"] = eff["rms"]
    for a in axes:
        out[f"control_effort_rms_{a}_rad"] = eff[f"rms_{a}"]
    out["control_effort_change_rms_rad"] = eff["change_rms"]
    if all(f"reflex_{a}" in traj for a in axes):
        out.update(reflex_overrides(traj, axes))
    lat = latency_stats_us(np.asarray(traj["decision_us"]), p.latency_percentiles)
    for key, value in lat.items():
        out[f"decision_us_{key}"] = _json_number(value)
    out["steps"] = n
    out["eval_start_step"] = int(win.start)
    out["eval_steps"] = int(n_eval)
    out["position_source"] = "true"
    out["params"] = p.to_dict()
    for key, value in meta.items():
        if key in out:
            raise ValueError(f"meta key {key!r} collides with a metric name")
        out[key] = value
    out["completed"] = bool(meta["completed"])
    return out


def run_params(metrics: Mapping[str, object] | None) -> MetricsParams:
    """The :class:`MetricsParams` recorded in a run's metrics (``"params"``), else defaults."""
    params = metrics.get("params") if metrics else None
    if isinstance(params, Mapping):
        return MetricsParams.from_dict(params)
    return MetricsParams()
