"""Figures a person can read: the error PSD of a ball at rest says so instead of drawing the
rounding residue of a constant signal (around 1e-69 m^2/Hz)."""

from __future__ import annotations

import numpy as np

from snnctl.cli.compare import main as compare_main
from snnctl.metrics import MetricsParams, compute_metrics, welch_psd
from snnctl.plants.plate import TRAJECTORY_COLUMNS
from snnctl.plants.plate_figures import figure_psd, plot_run, psd_for_plot
from snnctl.runfiles import write_metrics_json, write_trajectory_csv

N = 600
PARAMS = MetricsParams(nperseg=256)
REST_X_M = 0.0042
"""Where the ball rests on the x axis (inside the friction dead zone)."""


def resting_trajectory(seed: int) -> dict:
    """x error constant (the ball at rest), y error a noisy decaying oscillation."""
    rng = np.random.default_rng(seed)
    t = (np.arange(N) + 1) * 0.02
    traj = {c: np.zeros(N) for c in TRAJECTORY_COLUMNS}
    traj["step"] = np.arange(N)
    traj["t_s"] = t
    traj["true_x_m"] = np.full(N, REST_X_M)
    traj["true_y_m"] = 0.01 * np.exp(-t / 5) * np.sin(2 * np.pi * 0.7 * t) \
        + 1e-4 * rng.standard_normal(N)
    traj["x_m"], traj["y_m"] = traj["true_x_m"], traj["true_y_m"]
    traj["in_target"] = np.ones(N, dtype=bool)
    traj["decision_us"] = np.full(N, 50.0)
    return traj


def test_a_constant_error_has_no_spectrum_and_the_figure_says_so():
    traj = resting_trajectory(0)
    # what the figure used to draw: the constant's rounding residue
    residue = welch_psd(traj["true_x_m"][N // 2:], 50.0, 256, "hann", 0.5, "constant")[1]
    assert residue.max() < 1e-30
    psd = psd_for_plot(traj, PARAMS)
    assert np.isnan(psd.psd[:, 0]).all() and np.isfinite(psd.psd[:, 1]).all()
    assert psd.constant_m == (REST_X_M, None)
    fig = figure_psd([("lqr", psd.f_hz, psd.psd)], 1.0,
                     axis_notes=[["lqr: x error constant"], []])
    ax_x, ax_y = fig.axes
    drawn_x = [ln for ln in ax_x.get_lines() if ln.get_label() == "lqr"]
    assert not drawn_x                                 # no line of numerical noise
    assert any("constant" in t.get_text() for t in ax_x.texts)
    assert [ln.get_label() for ln in ax_y.get_lines()][:1] == ["lqr"]
    assert ax_y.get_ylim()[0] >= np.nanmax(psd.psd[:, 1]) / 1e12
    # the metrics agree: no HF ratio or decay for the constant axis
    m = compute_metrics(traj, PARAMS, meta={"seed": 0, "controller": "lqr", "mode": "sim",
                                            "completed": True})
    assert m["hf_power_ratio_x"] is None and m["hf_power_ratio_y"] is not None


def test_run_plots_and_the_comparison_note_the_resting_ball(tmp_path):
    for seed in (0, 1):
        run = tmp_path / f"run{seed}"
        traj = resting_trajectory(seed)
        traj["episode"] = np.zeros(N)
        traj["failed"] = np.zeros(N)
        write_trajectory_csv(run / "trajectory.csv", traj)
        write_metrics_json(run / "metrics.json", compute_metrics(
            traj, PARAMS, meta={"seed": seed, "controller": "lqr", "mode": "sim",
                                "completed": True}))
    paths = plot_run(tmp_path / "run0")
    assert any(p.name == "error_psd.png" for p in paths)
    assert compare_main([str(tmp_path), "--out", str(tmp_path / "report")]) == 0
    assert (tmp_path / "report" / "error_psd.png").stat().st_size > 5000


# ---- the plot worker: a run's figures drawn by a second process, the same as in process ----

def _plate_run_folder(tmp_path, name="run"):
    """A run folder with a trajectory and metrics, as a plate run leaves it before its plots."""
    run = tmp_path / name
    traj = resting_trajectory(1)
    write_trajectory_csv(run / "trajectory.csv", traj)
    write_metrics_json(run / "metrics.json", compute_metrics(
        traj, PARAMS, meta={"controller": "lqr", "seed": 1, "mode": "sim",
                               "completed": True}))
    return run


def test_the_plot_worker_draws_the_same_figures_as_the_process(tmp_path):
    from snnctl.runs.plot_worker import PlotJob, PlotWorker

    by_worker = _plate_run_folder(tmp_path, "worker")
    here = _plate_run_folder(tmp_path, "here")
    from snnctl.plants.plate_figures import FIGURE_FILES

    worker = PlotWorker("plate")
    proc = worker._proc
    worker.submit(PlotJob("plate", {"run_dir": str(by_worker), "params": PARAMS.to_dict(),
                                    "label": "lqr"}, needs_metrics=False))
    worker.wait()
    assert proc is not None and proc.returncode == 0    # the worker drew, not the fallback
    plot_run(here)                                  # params and label from metrics.json
    names = sorted(p.name for p in (here / "plots").glob("*.png"))
    assert names == sorted(FIGURE_FILES)
    assert sorted(p.name for p in (by_worker / "plots").glob("*.png")) == names
    for name in names:
        assert (by_worker / "plots" / name).read_bytes() == (here / "plots" / name).read_bytes()


def test_a_failed_plot_job_is_an_error_that_names_the_run(tmp_path):
    import pytest

    from snnctl.runs.plot_worker import PlotJob, PlotWorker

    missing = tmp_path / "no_such_run"
    worker = PlotWorker("plate")
    worker.submit(PlotJob("plate", {"run_dir": str(missing)}, needs_metrics=False))
    with pytest.raises(RuntimeError, match="no_such_run") as err:
        worker.wait()
    assert "trajectory.csv" in str(err.value)       # the worker's own error is in the message


def test_without_a_worker_the_job_runs_in_process_and_a_closed_worker_exits(tmp_path,
                                                                            monkeypatch):
    import sys

    import pytest

    from snnctl.runs.plot_worker import PlotJob, PlotWorker, run_plot_job

    with PlotWorker("plate") as idle:               # left without a job: stopped at once
        proc = idle._proc
        assert proc is not None and proc.poll() is None
    assert proc.returncode is not None
    monkeypatch.setattr(sys, "executable", str(tmp_path / "no_python_here"))
    run = _plate_run_folder(tmp_path)
    worker = PlotWorker("plate")                    # cannot start: the job runs here
    worker.submit(PlotJob("plate", {"run_dir": str(run)}, needs_metrics=False))
    worker.wait()
    assert len(list((run / "plots").glob("*.png"))) == 5    # (the five FIGURE_FILES)
    serial = _plate_run_folder(tmp_path, "serial")
    unstarted = PlotWorker("plate", start=False)    # a real plate's: no process, drawn here
    assert unstarted._proc is None
    unstarted.submit(PlotJob("plate", {"run_dir": str(serial)}, needs_metrics=False))
    unstarted.wait()
    assert len(list((serial / "plots").glob("*.png"))) == 5
    with pytest.raises(ValueError, match="plant.kind='nothing' is unknown; allowed"):
        run_plot_job(PlotJob("nothing", {}, needs_metrics=False))


def test_a_run_that_fails_stops_its_plot_worker(tmp_path, monkeypatch):
    """A run whose env cannot be made leaves no plot worker behind."""
    import pytest

    from snnctl.plants.plate import PlatePlant
    from snnctl.runs import session as runner
    from snnctl.spec import RunSpec

    started = []

    class Recorded(runner.PlotWorker):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            started.append(self._proc)

    def no_env(self, run_dir):
        raise OSError("no plate here")

    monkeypatch.setattr(runner, "PlotWorker", Recorded)
    monkeypatch.setattr(PlatePlant, "make_env", no_env)
    with pytest.raises(OSError, match="no plate here"):
        runner.run(RunSpec(controller="lqr", steps=1200, progress="none"), tmp_path / "run")
    assert len(started) == 1 and started[0] is not None
    assert started[0].returncode is not None        # stopped and reaped


def test_kept_rasters_are_drawn_labelled_into_plots_and_tensorboard(tmp_path):
    """Rasters survive their file bit for bit; the last is drawn into plots/, and at most
    TB_RASTERS_MAX evenly spaced ones (first and last among them) become TensorBoard images."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from snnctl.plants.raster_figures import TB_RASTERS_MAX, TB_TAG, draw_rasters
    from snnctl.runfiles import RASTERS_FILE, read_rasters, write_rasters

    rng = np.random.default_rng(0)
    steps = list(range(100, 100 * (TB_RASTERS_MAX + 6), 100))
    rasters = {s: {"CX": rng.random((30, 40)) < 0.1, "STR_D1": rng.random((30, 16)) < 0.2}
               for s in steps}
    write_rasters(tmp_path / RASTERS_FILE, rasters)
    back = read_rasters(tmp_path / RASTERS_FILE)
    assert list(back) == steps
    for s in steps:
        for pop in ("CX", "STR_D1"):
            np.testing.assert_array_equal(back[s][pop], rasters[s][pop])
    written = draw_rasters(tmp_path)
    assert (tmp_path / "plots" / "spike_raster.png") in written
    acc = EventAccumulator(str(tmp_path / "tb"), size_guidance={"images": 0})
    acc.Reload()
    images = acc.Images(TB_TAG)
    assert len(images) == TB_RASTERS_MAX
    assert images[0].step == steps[0] and images[-1].step == steps[-1]
    assert draw_rasters(tmp_path / "nothing") == []


def test_log_axis_ticks_keep_their_powers_and_a_label_stays_literal():
    """A figure's own tick labels (a log axis' 10^4) are typeset by matplotlib; a text that
    came from a run folder or an override (``$\\frac{$``) is drawn as written, never parsed
    as TeX (it would raise)."""
    from matplotlib.figure import Figure

    from snnctl.common.figures import png_bytes

    fig = Figure()
    ax = fig.add_subplot()
    ax.semilogx([1e3, 1e4, 1e5], [1.0, 2.0, 3.0], label="$\\frac{$")
    ax.set_title("a$b")
    ax.legend()
    assert png_bytes(fig).startswith(b"\x89PNG")
    ticks = [t for t in ax.xaxis.get_ticklabels() if t.get_text()]
    assert ticks and all(t.get_text().startswith("$\\mathdefault{10^{") for t in ticks)
    assert all(t.get_parse_math() for t in ticks)   # typeset, not shown as "$\mathdefault"
    assert not ax.title.get_parse_math()
    assert not ax.get_legend().get_texts()[0].get_parse_math()
