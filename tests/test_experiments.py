"""A miniature of each experiment, end to end through the CLI, and its report.

``+experiment=paper_comparison`` (5 rows x 2 evaluation seeds) and
``+experiment=learning_curves`` (2 methods x 2 plates x 1 training seed, budgets of about a
thousand env steps, 2 evaluation seeds), with runs of 600 steps (Welch segment 256) and PPO
rollouts of 4 x 128 steps, so that both take about a minute. The report's rows and columns,
one curve point per budget and method, and every metric of ``summary.csv`` recomputed from
the runs' ``trajectory.csv``; a failed or interrupted run is missing, never a zero.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy import stats
from test_cli import snnctl

from snnctl.cli.compare import main as compare_main
from snnctl.experiments import curves
from snnctl.metrics import MetricsParams, compute_metrics
from snnctl.runfiles import read_metrics_json, read_trajectory_csv

SMALL = ["steps=600", "eval.nperseg=256", "ppo.n_steps=128", "ppo.n_epochs=2",
         "progress=none", "plots=false", "hydra/launcher=basic"]
"""Overrides shrinking both experiments (the runs, PPO's rollouts)."""
BUDGETS = (512, 1536)
"""The learning curves' budgets: PPO's snapshots fall after its 1st and 2nd update."""
PPO_ROLLOUT = 8 * 128
"""PPO's rollout here: 8 plates (ppo.n_envs) x ppo.n_steps=128."""
EVAL_SEEDS = (100, 101)
METHODS = {"lqr": ("lqr", 0), "ppo": ("ppo", 2048), "ppo_matched": ("ppo", 1024),
           "bdm_snn_online": ("bdm_snn", 0), "bdm_snn_trained": ("bdm_snn", 1024)}
"""The paper comparison's rows: method -> (controller, training env steps) with
comparison.ppo_steps=2048, comparison.matched_steps=1024."""
TRAINING = ("train_env_steps", "train_wall_s", "macs_per_decision", "synops_per_decision")
"""What a run's metrics.json states besides what its trajectory gives: its training, and the
cost of a decision (PPO's multiply-accumulates, the BDM-SNN's synaptic operations)."""


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def metric_columns(row: dict[str, str]) -> list[str]:
    return [k for k in row if f"{k}_ci95" in row]


def recompute(run: Path) -> dict[str, object]:
    """Every metric of a run from its trajectory.csv (the parameters of its metrics.json)."""
    stored = read_metrics_json(run / "metrics.json")
    traj = read_trajectory_csv(run / "trajectory.csv")
    meta = {k: stored[k] for k in ("seed", "controller", "mode", "completed")}
    out = compute_metrics(traj, MetricsParams.from_dict(stored["params"]), meta=meta)
    out["failures"] = int(np.sum(traj["failed"]))
    out[curves.SIGMA] = curves.sigma_m(out)
    for k in TRAINING:
        if k in stored:
            out[k] = stored[k]
    return out


def check_cell(row: dict[str, str], metric: str, values: list[object]) -> None:
    """The row's mean, CI half width and count of ``metric`` are those of ``values``."""
    v = np.array([float(x) for x in values if x is not None], dtype=np.float64)
    assert int(row[f"{metric}_n"]) == v.size, metric
    if v.size == 0:
        assert row[metric] == "" and row[f"{metric}_ci95"] == "", metric
        return
    assert float(row[metric]) == pytest.approx(v.mean(), rel=1e-12, abs=1e-300), metric
    if v.size == 1:
        assert row[f"{metric}_ci95"] == "", metric
    else:
        half = stats.t.ppf(0.975, v.size - 1) * v.std(ddof=1) / math.sqrt(v.size)
        assert float(row[f"{metric}_ci95"]) == pytest.approx(half, rel=1e-9, abs=1e-300), \
            metric


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory):
    cwd = tmp_path_factory.mktemp("experiments")
    snnctl(["-m", "+experiment=paper_comparison", "seed=range(0,2)",
            "comparison.ppo_steps=2048", "comparison.matched_steps=1024",
            "hydra.sweep.dir=paper"] + SMALL, cwd)
    snnctl(["-m", "+experiment=learning_curves", "seed=0",
            f"learning_curve.budgets=[{','.join(map(str, BUDGETS))}]",
            f"learning_curve.eval_seeds=[{','.join(map(str, EVAL_SEEDS))}]",
            "hydra.sweep.dir=curves"] + SMALL, cwd)
    return cwd


def test_paper_comparison_report_rows_columns_and_recomputed_metrics(sweeps):
    report = sweeps / "paper" / "report"
    rows = read_csv(report / "summary.csv")
    assert {(r["controller"], r["method"]) for r in rows} == {
        (ctrl, method) for method, (ctrl, _) in METHODS.items()}
    assert {r["experiment"] for r in rows} == {"comparison"}
    for row in rows:
        method = row["method"]
        assert row["n_runs"] == "2", method
        assert float(row["train_env_steps"]) == METHODS[method][1], method
        if METHODS[method][1]:
            assert float(row["train_wall_s"]) > 0 and row["train_wall_s_ci95"] == "0.0"
        runs = sorted((sweeps / "paper").glob(f"*_{method}_s*"))
        assert len(runs) == 2
        recomputed = [recompute(r) for r in runs]
        names = metric_columns(row)
        assert {"std_error_x_m", "hf_power_ratio_x", "spectral_decay_x_db_dec",
                "time_in_target_frac", "failures", "decision_us_p50"} <= set(names)
        for m in names:
            check_cell(row, m, [r.get(m) for r in recomputed])
    md = (report / "summary.md").read_text()
    assert "| group | runs | training env steps | training wall (s) | σ_x (mm)" in md
    for method in METHODS:
        assert f"| {method} | 2 |" in md, method
    assert "## Verdicts" in md and "error_psd.png" in md
    assert (report / "error_psd.png").read_bytes()[:4] == b"\x89PNG"


def test_learning_curves_report_one_point_per_budget_and_method(sweeps):
    report = sweeps / "curves" / "report"
    rows = read_csv(report / "summary.csv")
    assert {r["experiment"] for r in rows} == {"learning_curve"}
    keys = [(r["controller"], r["plant"], int(r["budget"])) for r in rows]
    assert sorted(keys) == sorted((c, p, b) for c in ("bdm_snn", "ppo")
                                  for p in ("turbulent", "frictionless") for b in BUDGETS)
    assert list(rows[0])[:7] == ["experiment", "controller", "plant", "budget", "n_runs",
                                 "n_train_seeds", "train_env_steps"]
    jobs = {(j.controller, j.plant): j for j in
            (curves.load_job(p) for p in (sweeps / "curves").iterdir()
             if (p / curves.LEARNING_CURVE_FILE).is_file())}
    assert len(jobs) == 4 and all(j.status == curves.STATUS_DONE for j in jobs.values())
    for row in rows:
        job = jobs[(row["controller"], row["plant"])]
        budget = int(row["budget"])
        assert row["n_runs"] == str(len(EVAL_SEEDS)) and row["n_train_seeds"] == "1"
        runs = [curves.eval_dir(job.path, budget, s) for s in EVAL_SEEDS]
        recomputed = [recompute(r) for r in runs]
        steps = {r["train_env_steps"] for r in recomputed}
        # the SNN's snapshot is at the budget; PPO's after the first update at or past it
        expected = budget if row["controller"] == "bdm_snn" else \
            PPO_ROLLOUT * math.ceil(budget / PPO_ROLLOUT)
        assert steps == {expected} == {job.snapshots[budget]["env_steps"]}
        for m in metric_columns(row):
            # one training seed: the point is the mean over its evaluation runs
            vals = [r.get(m) for r in recomputed if r.get(m) is not None]
            check_cell(row, m, [float(np.mean(vals))] if vals else [])
    training = read_csv(report / "training.csv")
    assert len(training) == 4
    for t in training:
        assert float(t["train_wall_s"]) > 0 and float(t["env_steps_per_s"]) > 0
        assert t["seeds_trained"] == "1"
    md = (report / "summary.md").read_text()
    assert "## Learning curves" in md and "### Plate: turbulent" in md
    assert "not reached" in md or "budget" in md
    png = (report / curves.CURVE_FIGURE).read_bytes()
    assert png[:4] == b"\x89PNG" and len(png) > 20000


def test_a_failed_or_interrupted_run_is_missing_never_zero(sweeps, tmp_path):
    # learning curves: a job whose training fails (a budget too short for a training run)
    # and an evaluation that was interrupted
    src = sweeps / "curves"
    root = tmp_path / "curves"
    root.mkdir()
    for job in src.iterdir():
        if job.is_dir() and job.name != "report":
            shutil.copytree(job, root / job.name)
    good = next(p for p in root.iterdir() if p.name.startswith("ppo_turbulent"))
    from snnctl.cli.schemas import preset
    from snnctl.snn.config import BDMSNNConfig
    from snnctl.spec import RunSpec, TrainingSpec

    spec = RunSpec(seed=7, steps=600, plant=preset("plant", "turbulent"),
                   task=preset("task", "robust"), controller="bdm_snn",
                   controller_config=BDMSNNConfig(), metrics=MetricsParams(nperseg=256),
                   progress="none", plots=False, tb_every=0, tb_scalar_every=0,
                   checkpoint_every=0, train=TrainingSpec(cache_dir=str(tmp_path / "c")))
    bad = root / "bdm_snn_turbulent_s7"
    code = curves.run_learning_curve(spec, curves.LearningCurveSpec(   # 100 < 2 x nperseg
        budgets=(100,), eval_seeds=EVAL_SEEDS), bad, plant_name="turbulent")
    assert code == 1
    assert json.loads((bad / curves.LEARNING_CURVE_FILE).read_text())["status"].startswith(
        "training failed")
    cut = curves.eval_dir(good, BUDGETS[0], EVAL_SEEDS[0]) / "metrics.json"
    m = json.loads(cut.read_text())
    m.update(completed=False, time_in_target_frac=0.0)
    cut.write_text(json.dumps(m))
    assert compare_main([str(root), "--out", str(tmp_path / "report")]) == 0
    rows = {(r["controller"], r["plant"], int(r["budget"])): r
            for r in read_csv(tmp_path / "report" / "summary.csv")}
    assert rows[("bdm_snn", "turbulent", 100)]["n_train_seeds"] == "0"
    assert rows[("bdm_snn", "turbulent", 100)]["time_in_target_frac"] == ""   # missing
    assert rows[("bdm_snn", "turbulent", BUDGETS[0])]["n_train_seeds"] == "1"  # seed 0 only
    ppo = rows[("ppo", "turbulent", BUDGETS[0])]
    assert ppo["n_runs"] == "1"                      # the interrupted run is not averaged
    kept = read_metrics_json(curves.eval_dir(good, BUDGETS[0], EVAL_SEEDS[1]) / "metrics.json")
    assert float(ppo["time_in_target_frac"]) == kept["time_in_target_frac"]
    md = (tmp_path / "report" / "summary.md").read_text()
    missing = md.split("### Missing points")[1]
    assert "training failed" in missing and "bdm_snn_turbulent_s7" in missing
    assert "incomplete" in missing
    # the paper comparison: a trained-SNN run that never wrote its metrics
    paper = tmp_path / "paper"
    shutil.copytree(sweeps / "paper", paper, ignore=shutil.ignore_patterns("report"))
    lost = sorted(paper.glob("*_bdm_snn_trained_s*"))[0]
    for name in ("metrics.json", "trajectory.csv"):
        (lost / name).unlink()
    assert compare_main([str(paper), "--out", str(tmp_path / "r2"), "--group-by",
                         "method"]) == 0
    row = next(r for r in read_csv(tmp_path / "r2" / "summary.csv")
               if r["method"] == "bdm_snn_trained")
    assert row["n_runs"] == "1"
    md = (tmp_path / "r2" / "summary.md").read_text()
    assert "| bdm_snn_trained | 1/2 |" in md
    assert f"`{lost.resolve()}` (bdm_snn_trained): failed" in md


def test_learning_curve_settings_are_validated():
    with pytest.raises(ValueError, match="budgets"):
        curves.LearningCurveSpec(budgets=(5000, 1000))
    with pytest.raises(ValueError, match="eval_seeds"):
        curves.LearningCurveSpec(eval_seeds=(1, 1))
    with pytest.raises(ValueError, match="target_frac"):
        curves.LearningCurveSpec(target_frac=1.5)
    assert dataclasses.asdict(curves.LearningCurveSpec())["budgets"] == (5000, 20000, 100000,
                                                                        500000)


@pytest.mark.parametrize("override, words", [
    ("learning_curve.budgets=[2000,1000]", "learning_curve.budgets"),
    ("controller=lqr", "does not learn"),
    ("learning_curve.budget=[1000]", "budget"),
])
def test_a_bad_learning_curve_fails_at_start_naming_the_value(tmp_path, override, words):
    proc = snnctl(["+experiment=learning_curves", override, "hydra.run.dir=job"], tmp_path,
                  check=False)
    assert proc.returncode != 0 and words in proc.stderr, proc.stderr
    assert not (tmp_path / "job" / curves.LEARNING_CURVE_FILE).exists()
