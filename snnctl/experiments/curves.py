"""Learning curves (``+experiment=learning_curves``): performance against training env steps.

One *job* of the sweep is one (method, plate, training seed): :func:`run_learning_curve`
trains the controller on the plate up to the largest budget with a snapshot at each budget
(:func:`snnctl.experiments.training.train`: the BDM-SNN through the runner with the ``train_robust``
recipe, PPO with stable-baselines3; both kept in ``train.cache_dir``), then evaluates every
snapshot on every evaluation seed with the runner — the run's ``steps`` (5000) on the same
plate, learning on for the BDM-SNN (``controller.learn``) — into
``<job>/evals/b<budget>_s<seed>/`` (ordinary run folders). ``<job>/learning_curve.json``
(:data:`LEARNING_CURVE_FILE`) records the plan, the training's snapshots (env steps, wall
time) and how far the job got; a job whose training failed or was interrupted says so there
and has no evaluation of it, so the report shows it as missing, never as a zero.

The report (:func:`curve_report`, drawn by ``snnctl-compare`` beside the ordinary
comparison): per (method, plate, budget) a *point* — per training seed the mean over its
evaluation runs, then the mean over training seeds with its 95 % Student-t interval — of
every metric, the env steps at which the mean time in target first reaches
``target_frac`` ("not reached" otherwise), the training wall time and env steps/s, and the
figure :data:`CURVE_FIGURE` (log-x; time in target, sigma and falls per run against
training env steps, one panel column per plate, CI bands over training seeds).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from snnctl.common.io import atomic_write_json
from snnctl.controllers.base import CONTROLLERS
from snnctl.experiments.records import (
    LEARNING_CURVE_FILE,
    STATUS_FAILED,
    STATUS_OK,
    RunRecord,
    load_run,
    read_hydra_yaml,
)
from snnctl.experiments.stats import mean_ci, metric_names, stat_columns
from snnctl.experiments.training import TrainingInterrupted, train
from snnctl.runs import session
from snnctl.spec import RunSpec, TrainingSpec

log = logging.getLogger("snnctl")

EVALS_DIR = "evals"
"""Sub-folder of a job holding its evaluation runs."""
CURVE_FIGURE = "learning_curves.png"
"""The report's learning-curve figure."""
TIME_IN_TARGET = "time_in_target_frac"
"""The metric of the target threshold."""
SIGMA = "std_error_m"
"""Derived metric of the curves: the mean of the two axes' error std, m (per run)."""
FALLS = "failures"
"""Falls off the plate per evaluation run."""
CURVE_METRICS = (TIME_IN_TARGET, SIGMA, FALLS)
"""The metrics of the figure's rows, top to bottom."""
ROW_LABELS = {TIME_IN_TARGET: ("time in target (last half)", 1.0),
              SIGMA: ("σ of the error (mm)", 1e3), FALLS: ("falls per run", 1.0)}
"""The figure's rows: metric -> (y label, scale)."""
STATUS_DONE = "done"
"""A job that trained and ran every evaluation."""
PLATE_ORDER = ("turbulent", "frictionless")
"""Plates of the report in this order (the experiment's panels), any other after them."""


def plate_order(plants) -> list[str]:
    """``plants`` (names) in :data:`PLATE_ORDER`, the others after them sorted."""
    known = [p for p in PLATE_ORDER if p in set(plants)]
    return known + sorted(set(plants) - set(known))


def sigma_m(metrics: dict[str, Any]) -> float | None:
    """:data:`SIGMA` of one run's metrics: (std_error_x_m + std_error_y_m) / 2 (None if
    either is missing)."""
    x, y = _number(metrics.get("std_error_x_m")), _number(metrics.get("std_error_y_m"))
    if x is None or y is None:
        return None
    return (x + y) / 2.0


def _number(v: object) -> float | None:
    """``v`` as a float when it is an int or a float (not a bool); None otherwise."""
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None


@dataclass(frozen=True)
class LearningCurveSpec:
    """What a learning-curve job measures (``learning_curve.*``); the training recipe is
    the run's ``train`` (episode length, cache), the training seed the run's ``seed``."""

    budgets: tuple[int, ...] = (5000, 20000, 100000, 500000)
    """Training env steps (summed over all training plates) at which snapshots are
    evaluated, increasing."""
    eval_seeds: tuple[int, ...] = (100, 101, 102, 103, 104)
    """Seeds of the evaluation runs of every snapshot (none used by a training seed's
    plates: PPO's plates i are seeded training seed + i)."""
    target_frac: float = 0.9
    """The time in target whose first reaching is reported (env steps)."""

    def __post_init__(self) -> None:
        for name in ("budgets", "eval_seeds"):
            value = tuple(getattr(self, name))
            if not value or any(not isinstance(v, int) or isinstance(v, bool) for v in value):
                raise ValueError(f"learning_curve.{name}={list(value)!r} must be a non-empty "
                                 f"list of integers")
            object.__setattr__(self, name, value)
        if list(self.budgets) != sorted(set(self.budgets)) or self.budgets[0] < 1:
            raise ValueError(f"learning_curve.budgets={list(self.budgets)!r} must be "
                             f"increasing env-step counts >= 1")
        if len(set(self.eval_seeds)) != len(self.eval_seeds):
            raise ValueError(f"learning_curve.eval_seeds={list(self.eval_seeds)!r} must not "
                             f"repeat a seed")
        if not (isinstance(self.target_frac, (int, float)) and 0 < self.target_frac <= 1):
            raise ValueError(f"learning_curve.target_frac={self.target_frac!r} must be in "
                             f"(0, 1]")


def eval_dir(job_dir: Path, budget: int, seed: int) -> Path:
    """The folder of the evaluation of the snapshot at ``budget`` on ``seed``."""
    return Path(job_dir) / EVALS_DIR / f"b{int(budget)}_s{int(seed)}"


# ----------------------------------------------------------------------------------------
# the job
def run_learning_curve(spec: RunSpec, curve: LearningCurveSpec, job_dir: Path,
                       plant_name: str) -> int:
    """One job: train ``spec``'s controller with seed ``spec.seed`` (recipe ``spec.train``)
    with a snapshot at each budget, then evaluate each snapshot on each evaluation seed.

    ``spec`` is the job's :class:`~snnctl.spec.RunSpec` (its ``steps``, plate, task,
    controller, settings are those of every evaluation run). Returns 0 when every
    evaluation completed, 1 when the training or an evaluation failed (recorded in
    :data:`LEARNING_CURVE_FILE`), or the exit status of a signal that stopped it. Raises
    ``ValueError`` before anything is written for a controller that does not learn.
    """
    if not CONTROLLERS.get(spec.controller).learns:
        raise ValueError(f"controller={spec.controller!r} does not learn: a learning curve is "
                         f"of a learning controller (bdm_snn, ppo)")
    job_dir = Path(job_dir)
    job_dir.mkdir(parents=True, exist_ok=True)
    record: dict[str, Any] = {
        "format": "snnctl-learning-curve", "version": 1, "controller": spec.controller,
        "plant": plant_name, "train_seed": spec.seed, "budgets": list(curve.budgets),
        "eval_seeds": list(curve.eval_seeds), "eval_steps": spec.steps,
        "target_frac": curve.target_frac, "train_episode_steps": spec.train.episode_steps,
        "status": "training", "training": None, "evals": {}}
    path = job_dir / LEARNING_CURVE_FILE
    atomic_write_json(path, record)
    try:
        trained = train(spec, curve.budgets, seed=spec.seed,
                        episode_steps=spec.train.episode_steps,
                        cache_dir=spec.train.cache_dir, work_dir=job_dir)
    except TrainingInterrupted as exc:
        record["status"] = f"training interrupted: {exc}"
        atomic_write_json(path, record)
        print(f"snnctl: {exc}")
        return exc.exit_code
    except Exception as exc:  # noqa: BLE001 - recorded; the sweep's other jobs go on
        record["status"] = f"training failed: {type(exc).__name__}: {exc}"
        atomic_write_json(path, record)
        log.exception("learning curve: the training failed")
        return 1
    record["training"] = {"entry": str(trained.entry), "reused": trained.reused,
                          "snapshots": [s.record() for s in trained.snapshots]}
    record["status"] = "evaluating"
    atomic_write_json(path, record)
    failed = 0
    for snap in trained.snapshots:
        for seed in curve.eval_seeds:
            espec = dataclasses.replace(spec, seed=seed, checkpoint=str(snap.path),
                                        train=TrainingSpec(), snapshot_steps=(),
                                        config_text=spec.config_text +
                                        f"\n# evaluation of the snapshot at {snap.budget} "
                                        f"env steps, seed {seed}")
            where = eval_dir(job_dir, snap.budget, seed)
            key = where.name
            try:
                session.run(espec, where)
                record["evals"][key] = "ok"
            except session.RunInterrupted as exc:
                record["evals"][key] = f"interrupted: {exc}"
                record["status"] = "interrupted"
                atomic_write_json(path, record)
                return exc.exit_code
            except Exception as exc:  # noqa: BLE001 - recorded; the other evaluations go on
                record["evals"][key] = f"failed: {type(exc).__name__}: {exc}"
                failed += 1
                log.exception("learning curve: evaluation %s failed", key)
            atomic_write_json(path, record)
    record["status"] = STATUS_DONE if not failed else f"{failed} evaluation(s) failed"
    atomic_write_json(path, record)
    return 0 if not failed else 1


# ----------------------------------------------------------------------------------------
# reading jobs
@dataclass
class CurveJob:
    """A learning-curve job folder as found by the report."""

    path: Path
    controller: str
    plant: str
    train_seed: Any
    budgets: tuple[int, ...]
    eval_seeds: tuple[int, ...]
    target_frac: float
    status: str
    snapshots: dict[int, dict[str, Any]] = field(default_factory=dict)
    """budget -> the snapshot's record (env_steps, wall_s)."""
    evals: dict[tuple[int, int], Any] = field(default_factory=dict)
    """(budget, eval seed) -> the evaluation's :class:`~.runs.RunRecord`."""


def load_job(folder: Path) -> CurveJob:
    """Read a job folder and its evaluation runs (never raises on bad files: the job's
    status and the evaluations' records say what is wrong)."""
    folder = Path(folder)
    try:
        rec = json.loads((folder / LEARNING_CURVE_FILE).read_text(encoding="utf-8"))
        if not isinstance(rec, dict):
            raise ValueError("not a JSON object")
        budgets = tuple(int(b) for b in rec["budgets"])
        seeds = tuple(int(s) for s in rec["eval_seeds"])
        job = CurveJob(path=folder, controller=str(rec["controller"]),
                       plant=str(rec["plant"]), train_seed=rec["train_seed"],
                       budgets=budgets, eval_seeds=seeds,
                       target_frac=float(rec["target_frac"]), status=str(rec["status"]))
        training = rec.get("training") or {}
        for s in training.get("snapshots", []):
            job.snapshots[int(s["budget"])] = dict(s)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        return _job_without_record(folder, f"no readable {LEARNING_CURVE_FILE} ({exc}): the "
                                           f"job stopped before training")
    for b in job.budgets:
        for s in job.eval_seeds:
            where = eval_dir(folder, b, s)
            if b not in job.snapshots:
                job.evals[(b, s)] = RunRecord(path=where, status=STATUS_FAILED,
                                              reason=f"not trained ({job.status})")
            elif not where.is_dir():
                job.evals[(b, s)] = RunRecord(path=where, status=STATUS_FAILED,
                                              reason=f"not evaluated ({job.status})")
            else:
                job.evals[(b, s)] = load_run(where)
    return job


def _job_without_record(folder: Path, reason: str) -> CurveJob:
    cfg = read_hydra_yaml(folder, "config.yaml") or {}
    hydra = read_hydra_yaml(folder, "hydra.yaml") or {}
    choices = (((hydra.get("hydra") or {}).get("runtime") or {}).get("choices") or {}) \
        if isinstance(hydra, dict) else {}
    curve = cfg.get("learning_curve") if isinstance(cfg, dict) else None
    curve = curve if isinstance(curve, dict) else {}
    ctrl = cfg.get("controller") if isinstance(cfg, dict) else None
    try:
        budgets = tuple(int(b) for b in curve.get("budgets", ()))
        seeds = tuple(int(s) for s in curve.get("eval_seeds", ()))
        frac = float(curve.get("target_frac", LearningCurveSpec.target_frac))
    except (TypeError, ValueError):
        budgets, seeds, frac = (), (), LearningCurveSpec.target_frac
    return CurveJob(path=folder,
                    controller=str((ctrl or {}).get("name", "?")) if isinstance(ctrl, dict)
                    else "?", plant=str(choices.get("plant", "?")),
                    train_seed=cfg.get("seed") if isinstance(cfg, dict) else None,
                    budgets=budgets, eval_seeds=seeds, target_frac=frac, status=reason)


# ----------------------------------------------------------------------------------------
# points
@dataclass
class CurvePoint:
    """One (method, plate, budget) of the curves, over its training seeds."""

    controller: str
    plant: str
    budget: int
    seeds_planned: int
    """Training seeds (jobs) of this method and plate."""
    n_runs: int
    """Evaluation runs averaged, over all training seeds."""
    stats: dict[str, Any]
    """Metric -> :class:`~.compare.Stat` over the training seeds' means."""
    per_seed: dict[Any, dict[str, float | None]]
    """Training seed -> metric -> the mean over its evaluation runs (seeds with a run)."""

    @property
    def label(self) -> str:
        return f"{self.controller}, plant={self.plant}, budget={self.budget}"


def _value(metrics: dict[str, Any], name: str) -> float | None:
    v = sigma_m(metrics) if name == SIGMA else metrics.get(name)
    if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(float(v)):
        return float(v)
    return None


def curve_points(jobs: Sequence[CurveJob], names: Sequence[str], confidence: float
                 ) -> list[CurvePoint]:
    """The points of every (method, plate, budget) of ``jobs``: per training seed the mean
    over its ok evaluation runs, then mean and CI over training seeds, of each of
    ``names`` (metrics, or :data:`SIGMA`)."""
    by_curve: dict[tuple[str, str], list[CurveJob]] = {}
    for job in jobs:
        by_curve.setdefault((job.controller, job.plant), []).append(job)
    points = []
    order = {p: i for i, p in enumerate(plate_order({j.plant for j in jobs}))}
    for (ctrl, plant), cjobs in sorted(by_curve.items(),
                                       key=lambda kv: (order[kv[0][1]], kv[0][0])):
        budgets = sorted({b for j in cjobs for b in j.budgets})
        for b in budgets:
            per_seed: dict[Any, dict[str, float | None]] = {}
            n_runs = 0
            for job in cjobs:
                runs = [r for (bb, _), r in sorted(job.evals.items())
                        if bb == b and r.status == STATUS_OK]
                if not runs:
                    continue
                n_runs += len(runs)
                per_seed[job.train_seed] = {}
                for m in names:
                    vals = [v for v in (_value(r.metrics, m) for r in runs) if v is not None]
                    per_seed[job.train_seed][m] = float(np.mean(vals)) if vals else None
            stats = {m: mean_ci([s[m] for s in per_seed.values()], confidence) for m in names}
            points.append(CurvePoint(ctrl, plant, b, len(cjobs), n_runs, stats, per_seed))
    return points


@dataclass
class CurveSummary:
    """Per (method, plate): reaching the target fraction, and the cost of training."""

    controller: str
    plant: str
    target_frac: float
    reached_env_steps: float | None
    """Mean training env steps of the first budget whose mean time in target reaches
    ``target_frac`` (None: not reached at any budget with a value)."""
    reached_budget: int | None
    best: tuple[int, float] | None
    """(budget, mean time in target) of the best point."""
    missing_budgets: tuple[int, ...]
    """Budgets without any value (every training seed missing there)."""
    max_budget: int
    wall_s: Any
    """:class:`~.compare.Stat` of the training wall time to the largest budget, s."""
    env_steps_per_s: Any
    """:class:`~.compare.Stat` of training env steps per second (to the largest budget)."""
    seeds_trained: int
    seeds_planned: int


def curve_summaries(jobs: Sequence[CurveJob], points: Sequence[CurvePoint],
                    confidence: float) -> list[CurveSummary]:
    """One :class:`CurveSummary` per (method, plate) of ``jobs``."""
    out = []
    order = {p: i for i, p in enumerate(plate_order({j.plant for j in jobs}))}
    keys = sorted({(j.controller, j.plant) for j in jobs}, key=lambda k: (order[k[1]], k[0]))
    for ctrl, plant in keys:
        cjobs = [j for j in jobs if (j.controller, j.plant) == (ctrl, plant)]
        frac = cjobs[0].target_frac
        pts = sorted((p for p in points if (p.controller, p.plant) == (ctrl, plant)),
                     key=lambda p: p.budget)
        reached = None
        best = None
        missing = []
        for p in pts:
            s = p.stats.get(TIME_IN_TARGET)
            if s is None or s.mean is None:
                missing.append(p.budget)
                continue
            if best is None or s.mean > best[1]:
                best = (p.budget, s.mean)
            if reached is None and s.mean >= frac:
                reached = p
        max_budget = max((b for j in cjobs for b in j.budgets), default=0)
        walls, rates = [], []
        for j in cjobs:
            snap = j.snapshots.get(max_budget)
            if snap and snap.get("wall_s"):
                walls.append(float(snap["wall_s"]))
                rates.append(float(snap["env_steps"]) / float(snap["wall_s"]))
        env_stat = reached.stats.get("train_env_steps") if reached is not None else None
        out.append(CurveSummary(
            controller=ctrl, plant=plant, target_frac=frac,
            reached_env_steps=(env_stat.mean if env_stat is not None and env_stat.mean
                               is not None else (float(reached.budget) if reached else None)),
            reached_budget=reached.budget if reached else None, best=best,
            missing_budgets=tuple(missing), max_budget=max_budget,
            wall_s=mean_ci(walls, confidence), env_steps_per_s=mean_ci(rates, confidence),
            seeds_trained=len(walls), seeds_planned=len(cjobs)))
    return out


# ----------------------------------------------------------------------------------------
# report pieces
def point_names(jobs: Sequence[CurveJob]) -> list[str]:
    """Metrics of the points: every metric of the ok evaluation runs, and :data:`SIGMA`."""
    runs = [r for j in jobs for r in j.evals.values() if r.status == STATUS_OK]
    names = metric_names(runs)
    return names + [SIGMA] if SIGMA not in names else names


def _fmt_steps(v: float | None) -> str:
    return "—" if v is None else f"{v:,.0f}"


def _fmt_steps_stat(s: Any) -> str:
    if s is None or s.mean is None:
        return "—"
    return _fmt_steps(s.mean) + (f" ± {s.ci_half:,.0f}" if s.ci_half else "")


def _fmt_stat(s: Any, scale: float = 1.0, digits: int = 3) -> str:
    if s is None or s.mean is None:
        return "—"
    if s.ci_half is None:
        return f"{s.mean * scale:.{digits}g}"
    return f"{s.mean * scale:.{digits}g} ± {s.ci_half * scale:.2g}"


def _budget_text(budget_sets: Sequence[tuple[int, ...]]) -> str:
    """The jobs' budgets in words: one list when every job has the same."""
    texts = [", ".join(f"{b:,}" for b in budgets) for budgets in budget_sets]
    return texts[0] if len(texts) == 1 else "; ".join(f"({t})" for t in texts)


def markdown(jobs: Sequence[CurveJob], points: Sequence[CurvePoint],
             summaries: Sequence[CurveSummary], figure: Path | None,
             confidence: float) -> list[str]:
    """The learning-curve section of ``summary.md`` (lines)."""

    pct = f"{confidence * 100:g} %"
    seeds = sorted({s for j in jobs for s in j.eval_seeds})
    steps = sorted({j.budgets for j in jobs})
    lines = ["## Learning curves", "",
             f"Jobs (method × plate × training seed): {len(jobs)}. Evaluation seeds: {seeds}."
             f" Budgets (training env steps): {_budget_text(steps)}. Each point: per training "
             f"seed the mean "
             f"over its evaluation runs, then the mean over training seeds ± half width of "
             f"the {pct} Student-t interval (seeds k/N: training seeds with a value / "
             f"planned). Env steps: training environment steps summed over all training "
             f"plates (PPO's snapshot is taken after the first update at or past the "
             f"budget). σ = mean of the axes' error std; falls per evaluation run.", ""]
    for plant in plate_order({p.plant for p in points}):
        lines += [f"### Plate: {plant}", "",
                  "| method | budget | env steps | seeds | runs | time in target | σ (mm) | "
                  "σ_x (mm) | σ_y (mm) | falls per run | RMS radial (mm) | "
                  "time to target (s) |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for p in (q for q in points if q.plant == plant):
            st = p.stats
            lines.append(
                f"| {p.controller} | {p.budget:,} | "
                f"{_fmt_steps_stat(st.get('train_env_steps'))} "
                f"| {len(p.per_seed)}/{p.seeds_planned} | {p.n_runs} | "
                f"{_fmt_stat(st.get(TIME_IN_TARGET))} | {_fmt_stat(st.get(SIGMA), 1e3)} | "
                f"{_fmt_stat(st.get('std_error_x_m'), 1e3)} | "
                f"{_fmt_stat(st.get('std_error_y_m'), 1e3)} | {_fmt_stat(st.get(FALLS))} | "
                f"{_fmt_stat(st.get('rms_radial_error_m'), 1e3)} | "
                f"{_fmt_stat(st.get('time_to_target_s'))} |")
        lines.append("")
    lines += ["### Reaching the target fraction, and the cost of training", "",
              "| method | plate | env steps to reach it | best time in target | training "
              "wall time to the largest budget (s) | env steps/s | seeds trained |",
              "|---|---|---|---|---|---|---|"]
    for s in summaries:
        if s.reached_budget is not None:
            reach = (f"{_fmt_steps(s.reached_env_steps)} (budget {s.reached_budget:,}; "
                     f"≥ {s.target_frac:g})")
        else:
            reach = f"not reached (≥ {s.target_frac:g})"
        if s.missing_budgets:
            reach += f"; no value at {list(s.missing_budgets)}"
        best = "—" if s.best is None else f"{s.best[1]:.3f} at {s.best[0]:,}"
        lines.append(f"| {s.controller} | {s.plant} | {reach} | {best} | "
                     f"{_fmt_stat(s.wall_s, digits=4)} ({s.max_budget:,} steps) | "
                     f"{_fmt_stat(s.env_steps_per_s, digits=4)} | "
                     f"{s.seeds_trained}/{s.seeds_planned} |")
    lines.append("")
    lines += ["### Missing points", ""] + missing_lines(jobs) + [""]
    if figure is not None:
        lines += [f"![learning curves]({figure.name})", ""]
    return lines


STATUS_WORDS = {"training": "training not finished (still running, or the job stopped "
                            "during it)",
                "evaluating": "evaluations not finished (still running, or the job stopped "
                              "during them)"}
"""How the report words a job's recorded status that is not final."""


def missing_lines(jobs: Sequence[CurveJob]) -> list[str]:
    """The report's list of what is missing: each job that did not finish (with how many
    of its evaluations that leaves out) and each evaluation of a trained snapshot that is
    not averaged (with why)."""
    lines = []
    for j in jobs:
        bad = [(k, r) for k, r in sorted(j.evals.items()) if r.status != STATUS_OK]
        who = f"{j.controller}, {j.plant}, training seed {j.train_seed}"
        if j.status != STATUS_DONE:
            lines.append(f"- job `{j.path}` ({who}): {STATUS_WORDS.get(j.status, j.status)}"
                         f"; {len(bad)} of {len(j.evals)} evaluations missing")
        for (b, seed), r in bad:
            if b in j.snapshots and (r.path.is_dir() or j.status == STATUS_DONE):
                lines.append(f"  - `{r.path}` (budget {b}, evaluation seed {seed}): "
                             f"{r.status} — {r.reason}")
    return lines or ["None: every job trained and every evaluation completed."]


def csv_rows(points: Sequence[CurvePoint], names: Sequence[str]
             ) -> list[dict[str, Any]]:
    """The rows of ``summary.csv`` of the points (see :mod:`.compare`): ``experiment``,
    ``controller``, ``plant``, ``budget``, ``n_runs``, ``n_train_seeds``, and per metric the
    mean, ``_ci95`` and ``_n`` over training seeds."""
    return [{"experiment": "learning_curve", "controller": p.controller, "plant": p.plant,
             "budget": p.budget, "n_runs": p.n_runs, "n_train_seeds": len(p.per_seed),
             **stat_columns(p.stats, names)} for p in points]


def training_csv_rows(summaries: Sequence[CurveSummary]) -> list[dict[str, Any]]:
    """Rows of ``training.csv``: per (method, plate) the env steps to reach the target
    fraction (empty: not reached), and the training wall time and env steps/s."""
    return [{"controller": s.controller, "plant": s.plant, "target_frac": s.target_frac,
             "reached_env_steps": s.reached_env_steps, "reached_budget": s.reached_budget,
             "max_budget": s.max_budget, "train_wall_s": s.wall_s.mean,
             "train_wall_s_ci95": s.wall_s.ci_half, "env_steps_per_s": s.env_steps_per_s.mean,
             "env_steps_per_s_ci95": s.env_steps_per_s.ci_half,
             "seeds_trained": s.seeds_trained, "seeds_planned": s.seeds_planned}
            for s in summaries]


def curve_report(jobs: Sequence[CurveJob], out: Path, confidence: float
                 ) -> tuple[list[CurvePoint], list[str], list[CurveSummary], Path | None]:
    """Points, their metric names, the summaries and the figure (written into ``out``;
    None without any point with a value) of ``jobs``."""
    from snnctl.experiments import curve_figures  # matplotlib: loaded only to draw

    names = point_names(jobs)
    points = curve_points(jobs, names, confidence)
    summaries = curve_summaries(jobs, points, confidence)
    figure = None
    if any(p.stats[TIME_IN_TARGET].mean is not None for p in points):
        frac = jobs[0].target_frac if jobs else LearningCurveSpec.target_frac
        plants = plate_order({p.plant for p in points})
        figure = curve_figures.write_curves(Path(out) / CURVE_FIGURE, points, frac, plants,
                                            ROW_LABELS, TIME_IN_TARGET)
    return points, names, summaries, figure
