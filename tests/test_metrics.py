"""The evaluation metrics against analytic signals and hand-made trajectories."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy import signal

from snnctl import metrics as mt
from snnctl.metrics import MetricsParams, compute_metrics

FS_HZ = 50.0
NPERSEG = 512
DF_HZ = FS_HZ / NPERSEG


def psd(x, nperseg=NPERSEG):
    return mt.welch_psd(x, FS_HZ, nperseg, "hann", 0.5, "constant")


def t_axis(n):
    return np.arange(n) / FS_HZ


META = {"seed": 3, "controller": "hand", "mode": "sim", "completed": True}


def make_traj(err_x, err_y, target=(0.01, -0.02), cmd=None, decision_us=None):
    """Trajectory columns whose true position is target + error."""
    n = len(err_x)
    cmd = np.zeros((n, 2)) if cmd is None else cmd
    return {
        "t_s": (np.arange(n) + 1) / FS_HZ,
        "true_x_m": target[0] + np.asarray(err_x, dtype=float),
        "true_y_m": target[1] + np.asarray(err_y, dtype=float),
        "target_x_m": np.full(n, target[0]), "target_y_m": np.full(n, target[1]),
        "tilt_cmd_x_rad": cmd[:, 0], "tilt_cmd_y_rad": cmd[:, 1],
        "decision_us": np.full(n, 10.0) if decision_us is None else decision_us,
    }


# --- PSD ----------------------------------------------------------------------------------
@pytest.mark.parametrize("f0_hz", [0.7, 3.3, 12.5, 20.1])
def test_sine_psd_peak_within_one_bin(f0_hz):
    x = 0.01 * np.sin(2 * np.pi * f0_hz * t_axis(8192) + 0.3)
    f, p = psd(x)
    assert f[1] - f[0] == pytest.approx(DF_HZ)
    assert abs(f[np.argmax(p)] - f0_hz) <= DF_HZ


def test_hf_ratio_of_sines_below_and_above_cutoff():
    t = t_axis(8192)
    f, p_low = psd(np.sin(2 * np.pi * 0.3 * t))
    _, p_high = psd(np.sin(2 * np.pi * 4.0 * t))
    assert mt.hf_power_ratio(f, p_low, 1.0) < 1e-3
    assert mt.hf_power_ratio(f, p_high, 1.0) > 1 - 1e-3


WHITE_NOISE_TOL = 0.01
"""Stated tolerance of the white-noise HF ratio: with 30 000 samples (116 Welch segments) the
estimate's standard error is ~0.002 and the bin discretisation error < 0.002."""


@pytest.mark.parametrize("fc_hz", [0.5, 1.0, 2.0, 10.0])
def test_white_noise_hf_ratio(fc_hz):
    x = np.random.default_rng(7).standard_normal(30_000)
    f, p = psd(x)
    expected = (FS_HZ / 2 - fc_hz) / (FS_HZ / 2)
    assert mt.hf_power_ratio(f, p, fc_hz) == pytest.approx(expected, abs=WHITE_NOISE_TOL)


@pytest.mark.parametrize("kind", ["white", "sines_plus_noise", "coloured"])
def test_parseval_psd_integrates_to_variance(kind):
    rng = np.random.default_rng(11)
    n = 20_000
    t = t_axis(n)
    if kind == "white":
        x = 0.003 * rng.standard_normal(n)
    elif kind == "sines_plus_noise":
        x = (0.02 * np.sin(2 * np.pi * 0.8 * t) + 0.005 * np.sin(2 * np.pi * 6.1 * t + 1)
             + 0.001 * rng.standard_normal(n))
    else:  # first-order low-passed noise, pole 0.8 (time constant ~5 samples: its power lies
        # well above 1/segment, which the per-segment constant detrend would remove)
        x = signal.lfilter([1.0], [1.0, -0.8], rng.standard_normal(n))
        x -= x.mean()
    f, p = psd(x)
    integral = p.sum() * (f[1] - f[0])
    assert integral == pytest.approx(np.var(x), rel=0.05)


def test_welch_uses_the_given_parameters_not_scipy_defaults():
    x = np.random.default_rng(0).standard_normal(4000)
    f, p = mt.welch_psd(x, FS_HZ, 256, "hann", 0.5, "constant")
    assert f.shape == (129,)
    assert f[-1] == pytest.approx(FS_HZ / 2)


def test_short_signal_raises_instead_of_shrinking_the_segment():
    with pytest.raises(ValueError, match="too short"):
        psd(np.zeros(NPERSEG - 1))
    n = 2 * NPERSEG - 2  # evaluation window (last half) one sample short
    traj = make_traj(np.zeros(n), np.zeros(n))
    with pytest.raises(ValueError, match="too short.*nperseg=512"):
        compute_metrics(traj, MetricsParams(), meta=META)


def test_spectral_decay_of_power_laws():
    f = np.arange(0, 257) * DF_HZ
    for exponent in (1.0, 2.0, 3.5):
        p = np.zeros_like(f)
        p[1:] = f[1:] ** -exponent
        slope = mt.spectral_decay_db_per_decade(f, p, (0.5, 2.0))
        assert slope == pytest.approx(-10 * exponent, rel=1e-9)
    with pytest.raises(ValueError, match="bin"):
        mt.spectral_decay_db_per_decade(f, np.ones_like(f), (1.0, 1.05))


def test_hf_ratio_constant_signal_is_none_in_metrics():
    n = 1200
    noise = 0.001 * np.random.default_rng(3).standard_normal(n)
    # x: a ball resting off target (constant, not representable exactly after detrending)
    m = compute_metrics(make_traj(np.full(n, 0.0123), noise), MetricsParams(), meta=META)
    assert m["hf_power_ratio_x"] is None and m["spectral_decay_x_db_dec"] is None
    assert m["hf_power_ratio_x_0p5hz"] is None
    assert m["hf_power_ratio_y"] == pytest.approx(0.96, abs=0.03)
    json.dumps(m, allow_nan=False)  # NaN-free
    f = np.arange(5) * 1.0
    assert math.isnan(mt.hf_power_ratio(f, np.zeros(5), 1.0))


# --- time domain ---------------------------------------------------------------------------
def test_std_equals_numpy_on_the_evaluation_window():
    rng = np.random.default_rng(5)
    n = 2001
    ex = np.cumsum(rng.standard_normal(n)) * 1e-3
    ey = 0.004 * rng.standard_normal(n) + 0.01
    params = MetricsParams(eval_window_frac=0.5)
    m = compute_metrics(make_traj(ex, ey), params, meta=META)
    start = n - round(0.5 * n)
    assert m["eval_start_step"] == start and m["eval_steps"] == n - start
    assert m["std_error_x_m"] == pytest.approx(np.std(ex[start:]), rel=1e-12)
    assert m["std_error_y_m"] == pytest.approx(np.std(ey[start:]), rel=1e-12)
    r = np.hypot(ex[start:], ey[start:])
    assert m["mean_radial_error_m"] == pytest.approx(r.mean(), rel=1e-12)
    assert m["rms_radial_error_m"] == pytest.approx(np.sqrt(np.mean(r ** 2)), rel=1e-12)


def test_time_to_target_on_hand_made_trajectory():
    # 50 Hz, hold 1 s = 50 steps: out 20, in 30 (too short), out 10, in 70, out 70.
    inside = np.array([False] * 20 + [True] * 30 + [False] * 10 + [True] * 70 + [False] * 70)
    t = (np.arange(inside.size) + 1) / FS_HZ
    assert mt.time_to_target_s(inside, t, 1.0, FS_HZ) == pytest.approx(t[60])
    assert mt.time_to_target_s(inside, t, 0.5, FS_HZ) == pytest.approx(t[20])
    assert mt.time_to_target_s(inside, t, 2.0, FS_HZ) is None
    # a run cut off by the end of the trajectory before the hold time does not count
    tail = np.array([False] * 10 + [True] * 49)
    assert mt.time_to_target_s(tail, t[:59], 1.0, FS_HZ) is None
    # the same through compute_metrics, from positions (target half width 0.01 m)
    err = np.where(inside, 0.004, 0.03)
    m = compute_metrics(make_traj(err, -err), MetricsParams(nperseg=64), meta=META)
    assert m["time_to_target_s"] == pytest.approx(t[60])
    start = m["eval_start_step"]
    assert m["time_in_target_frac"] == pytest.approx(inside[start:].mean())
    # the run clock, not the plant clock t_s (which restarts at every episode reset)
    reset = make_traj(err, -err)
    reset["t_s"] = np.concatenate([reset["t_s"][:30], reset["t_s"][30:] - reset["t_s"][30]])
    again = compute_metrics(reset, MetricsParams(nperseg=64), meta=META)
    assert again["time_to_target_s"] == pytest.approx(61 / FS_HZ)
    never = compute_metrics(make_traj(np.full(200, 0.02), np.zeros(200)),
                            MetricsParams(nperseg=64), meta=META)
    assert never["time_to_target_s"] is None
    assert '"time_to_target_s": null' in json.dumps(never)


def test_in_target_needs_both_axes():
    e = np.array([[0.0, 0.0], [0.01, -0.01], [0.011, 0.0], [0.0, -0.0101]])
    assert mt.in_target_mask(e, 0.01).tolist() == [True, True, False, False]


def test_control_effort():
    n = 600
    cmd = np.zeros((n, 2))
    cmd[:, 0] = 0.02
    cmd[:, 1] = 0.03 * (-1.0) ** np.arange(n)
    eff = mt.control_effort_rad(cmd)
    assert eff["rms_x"] == pytest.approx(0.02)
    assert eff["rms_y"] == pytest.approx(0.03)
    assert eff["rms"] == pytest.approx(math.sqrt((0.02 ** 2 + 0.03 ** 2) / 2))
    assert eff["change_rms"] == pytest.approx(math.sqrt((0 + 0.06 ** 2) / 2))
    m = compute_metrics(make_traj(np.zeros(n), np.zeros(n), cmd=cmd), MetricsParams(nperseg=64),
                        meta=META)
    assert m["control_effort_rms_rad"] == pytest.approx(eff["rms"])


def test_latency_percentiles_match_numpy():
    d = np.random.default_rng(2).exponential(50.0, size=999)
    d[10] = np.nan  # a step without a timed decision is ignored
    out = mt.latency_stats_us(d, (50.0, 99.0, 99.9))
    ok = d[np.isfinite(d)]
    assert out["p50"] == pytest.approx(np.percentile(ok, 50))
    assert out["p99"] == pytest.approx(np.percentile(ok, 99))
    assert out["p99p9"] == pytest.approx(np.percentile(ok, 99.9))
    assert out["max"] == ok.max()


# --- compute_metrics contract and params ---------------------------------------------------
def test_compute_metrics_keys_params_and_meta():
    rng = np.random.default_rng(1)
    n = 1100
    traj = make_traj(0.01 * rng.standard_normal(n), 0.01 * rng.standard_normal(n),
                     decision_us=rng.uniform(5, 50, n))
    meta = dict(META, turbulence="on")
    m = compute_metrics(traj, MetricsParams(), meta=meta)
    for key in mt.REQUIRED_METRIC_KEYS + ("hf_power_ratio_x_0p5hz", "hf_power_ratio_y_2hz",
                                          "mean_radial_error_m", "decision_us_max",
                                          "control_effort_change_rms_rad"):
        assert key in m, key
    assert m["steps"] == n and m["turbulence"] == "on" and m["completed"] is True
    assert m["params"]["nperseg"] == 512 and m["params"]["fs_hz"] == 50.0
    assert MetricsParams.from_dict(m["params"]) == MetricsParams()
    assert m["position_source"] == "true"
    assert m["hf_power_ratio_x_0p5hz"] >= m["hf_power_ratio_x"] >= m["hf_power_ratio_x_2hz"]
    with pytest.raises(ValueError, match="meta lacks"):
        compute_metrics(traj, MetricsParams(), meta={"seed": 1})
    short = {k: v for k, v in traj.items() if k != "true_y_m"}
    with pytest.raises(ValueError, match="true_y_m"):
        compute_metrics(short, MetricsParams(), meta=META)


def test_metrics_use_the_true_not_the_measured_position():
    n = 1100
    traj = make_traj(np.zeros(n), np.zeros(n))
    traj["x_m"] = traj["true_x_m"] + np.random.default_rng(0).standard_normal(n)
    m = compute_metrics(traj, MetricsParams(), meta=META)
    assert m["std_error_x_m"] == 0.0


@pytest.mark.parametrize("field,value,match", [
    ("nperseg", 1, "nperseg"), ("window", "boxcar", "window"), ("cutoff_hz", 25.0, "cut-off"),
    ("overlap_frac", 1.0, "overlap_frac"), ("decay_band_hz", (2.0, 0.5), "decay_band_hz"),
    ("eval_window_frac", 0.0, "eval_window_frac"), ("hold_s", -1.0, "hold_s"),
    ("detrend", "none", "detrend"), ("fs_hz", float("nan"), "fs_hz"),
    ("target_half_width_m", 0.0, "target_half_width_m"),
])
def test_params_validation_names_the_field(field, value, match):
    with pytest.raises(ValueError, match=match):
        MetricsParams(**{field: value})


def test_for_run_matches_the_control_period():
    p = MetricsParams.for_run(0.01, 0.005)
    assert p.fs_hz == pytest.approx(100.0) and p.target_half_width_m == 0.005


def test_per_axis_rms_keeps_the_mean_and_the_reflex_is_counted_after_the_grace():
    n = 2000
    rng = np.random.default_rng(3)
    x = 0.002 + 0.001 * rng.standard_normal(n)
    traj = make_traj(x, np.zeros(n))
    m = compute_metrics(traj, MetricsParams(), meta=META)
    w = x[n // 2:]
    assert m["rms_error_x_m"] == pytest.approx(np.sqrt(np.mean(w ** 2)), rel=1e-12)
    assert m["rms_error_x_m"] > m["std_error_x_m"] and m["rms_error_y_m"] == 0.0
    assert "reflex_overrides" not in m                  # no reflex: no count
    rx, ry = np.zeros(n), np.zeros(n)
    rx[:mt.REFLEX_GRACE_STEPS] = 1                       # the start of an online run
    ry[[1500, 1501]] = 1
    m = compute_metrics({**traj, "reflex_x": rx, "reflex_y": ry}, MetricsParams(), meta=META)
    assert m["reflex_overrides"] == mt.REFLEX_GRACE_STEPS + 2
    assert m["reflex_override_frac"] == pytest.approx(2 / (2 * (n - mt.REFLEX_GRACE_STEPS)))
