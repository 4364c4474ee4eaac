"""Run-folder files and the comparison report over small simulated run folders.

The fixture runs are short episodes of the fixed reference policy
(:class:`snnctl.controllers.RegionPolicyController`) on :class:`BallOnPlateEnv`, written with
the run-folder writers the runner uses.
"""

from __future__ import annotations

import csv
import json
import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from snnctl.cli.compare import main
from snnctl.experiments.compare import GroupSummary, read_overrides, verdict
from snnctl.experiments.stats import Stat, mean_ci
from snnctl.metrics import (
    REQUIRED_METRIC_KEYS,
    MetricsParams,
    compute_metrics,
    incomplete_metrics,
)
from snnctl.physics.params import PlantParams
from snnctl.plants.plate import TRAJECTORY_COLUMNS
from snnctl.plants.plate_figures import FIGURE_FILES, plot_run
from snnctl.runfiles import (
    read_metrics_json,
    read_trajectory_csv,
    write_metrics_json,
    write_trajectory_csv,
)
from snnctl.runs import session
from snnctl.spec import RunSpec

STEPS = 400
"""Steps per fixture run (8 s at 50 Hz): the evaluation window (last half) holds 200 samples."""
NPERSEG = 128
"""Welch segment of the fixture runs (their evaluation window is shorter than the default)."""
SEEDS = (0, 1, 2)
TURBULENCE_HZ = (0.0, 0.5)
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def simulate(seed: int, turbulence_hz: float, steps: int) -> dict[str, np.ndarray]:
    """The trajectory of a run of the reference policy (the runner's, in a folder of its own;
    at least as long as the metrics' window needs)."""
    with tempfile.TemporaryDirectory() as d:
        return write_run(Path(d) / "run", seed, turbulence_hz, max(steps, 2 * NPERSEG))


def write_run(run_dir: Path, seed: int, turbulence_hz: float, steps: int = STEPS,
              completed: bool = True) -> dict[str, np.ndarray]:
    """A run folder of the reference policy (the runner's: trajectory.csv, metrics.json) and
    the .hydra/overrides.yaml a sweep's job has; returns its trajectory."""
    spec = RunSpec(seed=seed, steps=steps, plant=PlantParams(turbulence_rate_hz=turbulence_hz),
                   controller="region_policy", metrics=MetricsParams(nperseg=NPERSEG),
                   checkpoint_every=0, tb_every=0, tb_scalar_every=0, progress="none",
                   plots=False)
    session.run(spec, run_dir)
    (run_dir / ".hydra").mkdir(parents=True)
    (run_dir / ".hydra" / "overrides.yaml").write_text(
        f"- controller=region_policy\n- seed={seed}\n- env.turbulence_rate_hz={turbulence_hz}\n")
    if not completed:
        m = read_metrics_json(run_dir / "metrics.json")
        write_metrics_json(run_dir / "metrics.json", {**m, "completed": False})
    return read_trajectory_csv(run_dir / "trajectory.csv")


@pytest.fixture(scope="module")
def sweep(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("sweep")
    k = 0
    for turb in TURBULENCE_HZ:
        for seed in SEEDS:
            write_run(root / str(k), seed, turb)
            k += 1
    # an interrupted run (completed: false) with wild numbers that must not be averaged in
    write_run(root / "incomplete", 9, 0.5, completed=False)
    m = read_metrics_json(root / "incomplete" / "metrics.json")
    m["std_error_x_m"] = 1e3
    write_metrics_json(root / "incomplete" / "metrics.json", m)
    # a run the runner could not score (the ball fell too early): incomplete_metrics
    (root / "fell").mkdir()
    write_metrics_json(root / "fell" / "metrics.json", incomplete_metrics(
        {"seed": 8, "controller": "region_policy", "mode": "sim", "completed": True}, 90,
        "evaluation window too short"))
    # a run that crashed before writing metrics.json, and one with a corrupt metrics.json
    (root / "crashed" / ".hydra").mkdir(parents=True)
    (root / "crashed" / ".hydra" / "overrides.yaml").write_text("- seed=7\n")
    (root / "corrupt").mkdir()
    (root / "corrupt" / "metrics.json").write_text("{not json")
    return root


@pytest.fixture(scope="module")
def report(sweep, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("report")
    rc = main([str(sweep), "--out", str(out), "--group-by", "env.turbulence_rate_hz"])
    assert rc == 0
    return out


def read_csv(path: Path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# --- run files -----------------------------------------------------------------------------
def test_trajectory_csv_round_trips_bit_for_bit(tmp_path):
    traj = simulate(4, 0.5, 60)
    traj["extra_col"] = np.linspace(0, 1, len(traj["step"])) / 3
    path = write_trajectory_csv(tmp_path / "t.csv", traj, TRAJECTORY_COLUMNS)
    back = read_trajectory_csv(path)
    extras = sorted(set(traj) - set(TRAJECTORY_COLUMNS))
    assert "extra_col" in extras and list(back) == list(TRAJECTORY_COLUMNS) + extras
    for name, col in traj.items():
        assert np.array_equal(back[name], col.astype(back[name].dtype)), name
    assert back["in_target"].dtype == bool and back["step"].dtype == np.int64
    assert not list(tmp_path.glob(".*tmp"))  # atomic: no temporary left behind


def test_trajectory_csv_rejects_missing_or_ragged_columns(tmp_path):
    traj = simulate(4, 0.0, 10)
    with pytest.raises(ValueError, match="true_x_m"):
        write_trajectory_csv(tmp_path / "t.csv", {k: v for k, v in traj.items()
                                                  if k != "true_x_m"}, TRAJECTORY_COLUMNS)
    traj["env_reward_x"] = traj["env_reward_x"][:-1]
    with pytest.raises(ValueError, match="unequal lengths"):
        write_trajectory_csv(tmp_path / "t.csv", traj)
    (tmp_path / "bad.csv").write_text("step,t_s\n1,2\n")
    with pytest.raises(ValueError, match="lacks column"):
        read_trajectory_csv(tmp_path / "bad.csv", TRAJECTORY_COLUMNS)


def test_metrics_json_is_nan_free_and_requires_keys(tmp_path):
    n = 300
    traj = simulate(5, 0.0, n)
    m = compute_metrics(traj, MetricsParams(nperseg=NPERSEG), meta={
        "seed": 5, "controller": "region_policy", "mode": "sim", "completed": True})
    m["decision_us_max"] = float("nan")
    path = write_metrics_json(tmp_path / "metrics.json", m)
    json.loads(path.read_text(), parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
    assert read_metrics_json(path)["decision_us_max"] is None
    del m["seed"]
    with pytest.raises(ValueError, match="seed"):
        write_metrics_json(tmp_path / "m2.json", m, REQUIRED_METRIC_KEYS)
    # an interrupted run that could not be scored: missing metrics are written as null
    partial = {"seed": 1, "controller": "lqr", "mode": "sim", "completed": False, "steps": 40,
               "error": "too short"}
    back = read_metrics_json(write_metrics_json(tmp_path / "m3.json", partial,
                                                REQUIRED_METRIC_KEYS))
    assert back["std_error_x_m"] is None and back["error"] == "too short"
    with pytest.raises(ValueError, match="std_error_x_m"):
        write_metrics_json(tmp_path / "m4.json", dict(partial, completed=True),
                           REQUIRED_METRIC_KEYS)


def test_the_stored_metrics_score_the_written_trajectory(sweep):
    stored = read_metrics_json(sweep / "0" / "metrics.json")
    direct = compute_metrics(simulate(SEEDS[0], TURBULENCE_HZ[0], STEPS),
                             MetricsParams(nperseg=NPERSEG), meta={
                                 "seed": SEEDS[0], "controller": "region_policy",
                                 "mode": "sim", "completed": True})
    for key in ("std_error_x_m", "rms_radial_error_m", "time_in_target_frac",
                "control_effort_rms_rad", "time_to_target_s", "steps"):
        assert stored[key] == direct[key], key  # the CSV round trip loses nothing
    assert stored["params"]["nperseg"] == NPERSEG


def test_plot_run_writes_the_run_figures(sweep):
    paths = plot_run(sweep / "0")
    assert sorted(p.name for p in paths) == sorted(FIGURE_FILES)
    for p in paths:
        assert p.parent == sweep / "0" / "plots"
        assert p.read_bytes()[:8] == PNG_MAGIC and p.stat().st_size > 5000


# --- comparison ----------------------------------------------------------------------------
def test_table_equals_metrics_recomputed_from_trajectories(sweep, report):
    rows = read_csv(report / "summary.csv")
    assert len(rows) == len(TURBULENCE_HZ)
    checked = 0
    for row in rows:
        assert row["controller"] == "region_policy"
        turb = float(row["env.turbulence_rate_hz"])
        runs = [sweep / str(k) for k in range(len(SEEDS) * len(TURBULENCE_HZ))
                if (k // len(SEEDS)) == TURBULENCE_HZ.index(turb)]
        assert int(row["n_runs"]) == len(SEEDS)
        recomputed = []
        for run in runs:
            stored = read_metrics_json(run / "metrics.json")
            params = MetricsParams.from_dict(stored["params"])
            meta = {k: stored[k] for k in ("seed", "controller", "mode", "completed")}
            recomputed.append(compute_metrics(read_trajectory_csv(run / "trajectory.csv"),
                                              params, meta=meta))
        for metric in ("std_error_x_m", "std_error_y_m", "rms_radial_error_m",
                       "hf_power_ratio_x", "hf_power_ratio_y", "spectral_decay_x_db_dec",
                       "time_in_target_frac", "control_effort_rms_rad",
                       "control_effort_change_rms_rad"):
            # undefined values (None: e.g. the HF ratio of a ball resting in the dead zone,
            # whose error has no power) are left out, and counted in <metric>_n
            vals = np.array([m[metric] for m in recomputed if m[metric] is not None])
            assert int(row[f"{metric}_n"]) == len(vals), metric
            if len(vals) == 0:
                assert row[metric] == "" and row[f"{metric}_ci95"] == ""
                continue
            assert float(row[metric]) == pytest.approx(vals.mean(), rel=1e-12), metric
            if len(vals) == 1:
                assert row[f"{metric}_ci95"] == "", metric
                continue
            half = (stats.t.ppf(0.975, len(vals) - 1) * vals.std(ddof=1)
                    / math.sqrt(len(vals)))
            assert float(row[f"{metric}_ci95"]) == pytest.approx(half, rel=1e-9), metric
            checked += 1
    assert checked >= 12  # most metrics have a value in every run


def test_incomplete_and_failed_runs_are_listed_not_averaged(sweep, report):
    rows = read_csv(report / "summary.csv")
    for row in rows:
        assert float(row["std_error_x_m"]) < 1.0  # the incomplete run's 1e3 is not in
    runs = {Path(r["path"]).name: r for r in read_csv(report / "runs.csv")}
    assert runs["incomplete"]["status"] == "incomplete"
    assert runs["fell"]["status"] == "incomplete"
    assert "evaluation window too short" in runs["fell"]["reason"]
    assert runs["crashed"]["status"] == "failed" and "no metrics.json" in runs["crashed"]["reason"]
    assert runs["corrupt"]["status"] == "failed" and "JSON" in runs["corrupt"]["reason"]
    assert sum(r["status"] == "ok" for r in runs.values()) == len(SEEDS) * len(TURBULENCE_HZ)
    md = (report / "summary.md").read_text()
    section = md.split("## Runs not averaged")[1]
    for name in ("incomplete", "fell", "crashed", "corrupt"):
        assert f"{name}`" in section


def test_figures_written_and_summary_has_table_and_verdicts(report):
    for name in FIGURE_FILES:
        data = (report / name).read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 5000, name
    md = (report / "summary.md").read_text()
    assert "| region_policy, env.turbulence_rate_hz=0.0 | 3 |" in md
    assert "| region_policy, env.turbulence_rate_hz=0.5 | 3 |" in md
    verdicts = md.split("## Verdicts")[1].split("##")[0]
    assert "**std_error_x_m**: lowest is region_policy" in verdicts
    assert "intervals" in verdicts
    for name in FIGURE_FILES:
        assert f"({name})" in md


def test_group_by_controller_only_pools_every_complete_run(sweep, tmp_path, capsys):
    assert main([str(sweep / "0"), str(sweep / "1"), str(sweep / "incomplete"),
                 "--out", str(tmp_path)]) == 0
    rows = read_csv(tmp_path / "summary.csv")
    assert len(rows) == 1 and rows[0]["n_runs"] == "2"
    assert "not averaged" in capsys.readouterr().out


def test_no_usable_run_returns_error(tmp_path):
    (tmp_path / "empty").mkdir()
    assert main([str(tmp_path / "empty"), "--out", str(tmp_path / "out")]) == 1


def test_mean_ci_and_overrides(tmp_path):
    s = mean_ci([1.0, 2.0, 3.0, None], 0.95)
    assert s.n == 3 and s.mean == pytest.approx(2.0)
    assert s.ci_half == pytest.approx(stats.t.ppf(0.975, 2) * 1.0 / math.sqrt(3))
    one = mean_ci([4.0], 0.95)
    assert one.mean == 4.0 and one.ci_half is None
    (tmp_path / ".hydra").mkdir()
    (tmp_path / ".hydra" / "overrides.yaml").write_text(
        "- +experiment=paper_comparison\n- 'controller.name=a b'\n- seed=3\n")
    assert read_overrides(tmp_path) == {"experiment": "paper_comparison",
                                        "controller.name": "a b", "seed": "3"}


def test_group_by_override_suffix_and_mixed_params_are_flagged(sweep, tmp_path):
    assert main([str(sweep), "--out", str(tmp_path / "a"), "--group-by", "turbulence_rate_hz",
                 "mode"]) == 0
    rows = read_csv(tmp_path / "a" / "summary.csv")
    assert sorted(r["turbulence_rate_hz"] for r in rows) == ["0.0", "0.5"]
    assert {r["mode"] for r in rows} == {"sim"}
    assert "different metric parameters" not in (tmp_path / "a" / "summary.md").read_text()
    other = tmp_path / "other"
    write_run(other, 0, 0.0)
    m = read_metrics_json(other / "metrics.json")
    m["params"]["nperseg"] = 64
    write_metrics_json(other / "metrics.json", m)
    assert main([str(sweep / "0"), str(other), "--out", str(tmp_path / "b")]) == 0
    assert "different metric parameters" in (tmp_path / "b" / "summary.md").read_text()


def test_verdict_names_the_best_group_in_the_metric_s_direction():
    def group(label, std, frac):
        return GroupSummary(group=(label,), label=label, runs=[],
                            stats={"std_error_x_m": Stat(std, 0.001, 3),
                                   "time_in_target_frac": Stat(frac, 0.01, 3)})
    groups = [group("ppo", 0.002, 0.97), group("bdm_snn", 0.040, 0.03)]
    assert verdict("std_error_x_m", groups).startswith("**std_error_x_m**: lowest is ppo")
    line = verdict("time_in_target_frac", groups)
    assert line.startswith("**time_in_target_frac**: highest is ppo"), line
    assert "intervals do not overlap" in line


def test_labels_from_overrides_are_drawn_as_written(tmp_path):
    """An override value that matplotlib would parse as TeX (``$\\frac{$``) labels its group
    as written; the report is made, not a crash naming no run."""
    for k, note in enumerate(("$\\frac{$", "a$b")):
        run = tmp_path / "sweep" / str(k)
        write_run(run, k, 0.0)
        (run / ".hydra" / "overrides.yaml").write_text(
            f"- controller=region_policy\n- seed={k}\n- '+note={note}'\n")
    assert main([str(tmp_path / "sweep"), "--out", str(tmp_path / "out"), "--group-by",
                 "note"]) == 0
    assert "$\\frac{$" in (tmp_path / "out" / "summary.md").read_text()
    assert any(p.stat().st_size > 1000 for p in (tmp_path / "out").glob("*.png"))
