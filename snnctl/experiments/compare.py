"""Compare runs: ``snnctl-compare RUN_OR_SWEEP_DIR... --out DIR [--group-by KEY ...]``.

A run folder is any folder holding ``metrics.json``; each argument is a run folder or is
searched recursively for them (a Hydra sweep folder). Folders that look like runs (a
``.hydra/`` or ``trajectory.csv``) but have no ``metrics.json`` are reported as failed. A
folder holding ``learning_curve.json`` is a learning-curve job (``+experiment=
learning_curves``, :mod:`.curves`): its evaluation runs are read with it and reported as
learning curves, in the same report.

Runs are grouped by ``controller`` and by every ``--group-by`` key, looked up first among the
keys of ``metrics.json`` (e.g. ``mode``) and then among the Hydra overrides of
``.hydra/overrides.yaml`` (``env.turbulence_rate_hz=0.5`` gives key ``env.turbulence_rate_hz``;
a key also matches an override by its last dotted parts, e.g. ``turbulence_rate_hz``).

Only complete runs (``completed: true``) whose ``metrics.json`` and ``trajectory.csv`` both
read are averaged; every other run is listed in ``summary.md`` and ``runs.csv`` with why, and
counted in its group (``runs`` k/N): a failed or interrupted run is missing, never a zero.

Written into ``--out``:

- ``summary.csv``: one row per group (``experiment`` = ``comparison``) and, with learning
  curves, one per curve point (``experiment`` = ``learning_curve``, keys ``plant`` and
  ``budget``, ``n_train_seeds``); group keys, ``n_runs``, then per metric the columns
  ``<metric>`` (mean across runs; for a curve point across training seeds of each seed's mean
  over its evaluation runs), ``<metric>_ci95`` (half width of the 95 % Student-t confidence
  interval of the mean; empty for a single value) and ``<metric>_n`` (values: e.g.
  ``time_to_target_s`` is null for a run that never held the target). Full precision. The
  training a row's controller had (``train_env_steps``, ``train_wall_s``) comes first.
- ``summary.md``: the main table (training env steps and wall time, then the paper's
  metrics, as ``mean ± CI``), every metric, a verdict per metric (which group is lowest, or
  highest for :data:`~snnctl.metrics.HIGHER_IS_BETTER`, and whether the intervals
  overlap), the runs not averaged, the learning curves (:func:`.curves.markdown`) and the
  figures.
- ``runs.csv``: every run found, its group, status and reason; with learning curves
  ``curve_runs.csv`` (every planned evaluation) and ``training.csv`` (per method and plate:
  env steps to reach the target fraction, training wall time, env steps/s).
- The figures of :data:`snnctl.experiments.plots.FIGURE_FILES`: time-domain figures show one
  representative run per group (its lowest seed); the PSD figure shows, per group, the mean
  of its runs' Welch PSDs (evaluation window), log-log, with f_c marked (an axis whose error
  is constant has no spectrum and is said so on the figure). With learning curves
  :data:`.curves.CURVE_FIGURE`.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from snnctl.common.io import atomic_write_text
from snnctl.experiments import curves
from snnctl.experiments.records import (  # noqa: F401 (re-exported: the comparison's public names since it began)
    BASE_GROUP_KEY,
    MISSING_VALUE,
    OVERRIDES_FILE,
    SKIP_DIRS,
    STATUS_FAILED,
    STATUS_INCOMPLETE,
    STATUS_OK,
    RunRecord,
    discover,
    find_run_dirs,
    group_label,
    load_run,
    lookup,
    read_overrides,
)
from snnctl.experiments.stats import (
    TRAINING_KEYS,
    Stat,
    is_metric_value,
    mean_ci,
    metric_names,
    stat_columns,
)
from snnctl.metrics import HIGHER_IS_BETTER, run_params
from snnctl.plants.base import PLANTS
from snnctl.plants.plate_figures import ComparedGroup
from snnctl.runfiles import HYDRA_DIR, METRICS_FILE, TRAJECTORY_FILE

CONFIDENCE = 0.95
"""Confidence level of the intervals of the mean across seeds (Student t)."""
EXPERIMENT_COMPARISON = "comparison"
"""``experiment`` of the comparison's rows of ``summary.csv`` (the curves' rows:
``learning_curve``)."""
COST_KEYS = ("synops_per_decision", "macs_per_decision")
"""A decision's work, in each kind's own measure: a spiking network's synaptic operations
(spikes times fan-out), an artificial network's multiply-accumulates."""
NO_VERDICT = TRAINING_KEYS + COST_KEYS
"""Tabulated keys that get no verdict (they describe the rows, or measure their cost in units
that differ between rows)."""
MM = 1000.0
"""Millimetres per metre."""
MAX_LISTED = 20
"""Runs not averaged that ``snnctl-compare`` lists on the terminal (the report has all)."""
MAIN_COLUMNS = (
    ("train_env_steps", "training env steps", 1.0), ("train_wall_s", "training wall (s)", 1.0),
    ("std_error_x_m", "σ_x (mm)", MM), ("std_error_y_m", "σ_y (mm)", MM),
    ("rms_radial_error_m", "RMS radial (mm)", MM), ("hf_power_ratio_x", "HF ratio x", 1.0),
    ("hf_power_ratio_y", "HF ratio y", 1.0), ("spectral_decay_x_db_dec", "decay x (dB/dec)", 1.0),
    ("time_in_target_frac", "in target", 1.0), ("time_to_target_s", "time to target (s)", 1.0),
    ("failures", "falls per run", 1.0), ("decision_us_p50", "decision p50 (µs)", 1.0),
    ("synops_per_decision", "synaptic ops / decision", 1.0),
    ("macs_per_decision", "MACs / decision", 1.0))
"""The main table of ``summary.md``: (metric, heading, scale)."""


@dataclass
class GroupSummary:
    """Statistics of one group of runs."""

    group: tuple[str, ...]
    label: str
    runs: list[RunRecord]
    stats: dict[str, Stat]
    n_found: int = 0
    """Runs found in this group, averaged or not."""

    @property
    def n_found_label(self) -> str:
        """``k`` runs averaged, or ``k/N`` when N were found."""
        return str(len(self.runs)) if self.n_found <= len(self.runs) else \
            f"{len(self.runs)}/{self.n_found}"


# ----------------------------------------------------------------------------------------
# statistics
def summarise(records: Sequence[RunRecord], keys: Sequence[str], confidence: float
              ) -> tuple[list[GroupSummary], list[str]]:
    """Group the ok runs by ``keys`` and compute each metric's mean and CI per group.

    Sets each record's ``group``. Returns (groups sorted by label, metric names).
    """
    for rec in records:
        rec.group = tuple(lookup(rec, k) for k in keys)
    ok = [r for r in records if r.status == STATUS_OK]
    names = metric_names(ok)
    by_group: dict[tuple[str, ...], list[RunRecord]] = {}
    for rec in ok:
        by_group.setdefault(rec.group, []).append(rec)
    found: dict[tuple[str, ...], int] = {}
    for rec in records:
        found[rec.group] = found.get(rec.group, 0) + 1
    groups = []
    for g, runs in by_group.items():
        st = {m: mean_ci([r.metrics.get(m) if is_metric_value(r.metrics.get(m)) else None
                          for r in runs], confidence) for m in names}
        groups.append(GroupSummary(g, group_label(keys, g), runs, st, found[g]))
    groups.sort(key=lambda s: s.label)
    return groups, names


def _interval(s: Stat) -> tuple[float, float] | None:
    if s.mean is None or s.ci_half is None:
        return None
    return s.mean - s.ci_half, s.mean + s.ci_half


def verdict(metric: str, groups: Sequence[GroupSummary]) -> str:
    """One line: which group has the best mean (the lowest, the highest for a metric in
    :data:`~snnctl.metrics.HIGHER_IS_BETTER`) and whether the intervals overlap."""
    means = [(mean, g) for g in groups if (mean := g.stats[metric].mean) is not None]
    if len(means) < 2:
        return f"**{metric}**: fewer than two groups have a value; no comparison."
    higher = metric in HIGHER_IS_BETTER
    means.sort(key=lambda mean_group: mean_group[0], reverse=higher)
    have = [g for _, g in means]
    low = have[0]
    text = [f"**{metric}**: {'highest' if higher else 'lowest'} is {low.label} "
            f"({_fmt(low.stats[metric])})"]
    lo_int = _interval(low.stats[metric])
    for g in have[1:]:
        other = _interval(g.stats[metric])
        if g.stats[metric].mean == low.stats[metric].mean:
            rel = "equal means"
        elif lo_int is None or other is None:
            rel = "intervals undefined (a group has fewer than 2 runs)"
        elif lo_int[1] >= other[0] and other[1] >= lo_int[0]:
            rel = "intervals overlap"
        else:
            rel = "intervals do not overlap"
        text.append(f"vs {g.label} ({_fmt(g.stats[metric])}): {rel}")
    return "; ".join(text) + "."


def _fmt(s: Stat, total: int | None = None) -> str:
    if s.mean is None:
        body = "—"
    elif s.ci_half is None:
        body = f"{s.mean:.4g}"
    else:
        body = f"{s.mean:.4g} ± {s.ci_half:.2g}"
    if total is not None and s.n != total:
        body += f" (n={s.n}/{total})"
    return body


# ----------------------------------------------------------------------------------------
# outputs
def _csv_text(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in rows:
        w.writerow(["" if v is None else (repr(v) if isinstance(v, float) else v) for v in r])
    return buf.getvalue()


def comparison_rows(groups: Sequence[GroupSummary], keys: Sequence[str],
                    names: Sequence[str]) -> list[dict[str, Any]]:
    """The rows of ``summary.csv`` of the comparison's groups."""
    return [{"experiment": EXPERIMENT_COMPARISON, **dict(zip(keys, g.group)),
             "n_runs": len(g.runs), **stat_columns(g.stats, names)} for g in groups]


def summary_csv(rows: Sequence[dict[str, Any]], keys: Sequence[str], names: Sequence[str]
                ) -> str:
    """Text of ``summary.csv`` (see the module docstring): ``experiment``, the group keys
    (``keys``: every key any row has), ``n_runs`` (and ``n_train_seeds`` with learning
    curves), then ``<metric>``, ``<metric>_ci95``, ``<metric>_n`` for each of ``names``."""
    header = ["experiment"] + list(keys) + ["n_runs"]
    if any("n_train_seeds" in r for r in rows):
        header.append("n_train_seeds")
    for m in names:
        header += [m, f"{m}_ci95", f"{m}_n"]
    return _csv_text(header, [[r.get(h) for h in header] for r in rows])


def _csv_dicts(rows: Sequence[dict[str, Any]]) -> str:
    header = list(dict.fromkeys(k for r in rows for k in r))
    return _csv_text(header, [[r.get(h) for h in header] for r in rows])


def runs_csv(records: Sequence[RunRecord], keys: Sequence[str]) -> str:
    """Text of ``runs.csv``: path, group keys, seed, status, reason of every run found."""
    rows = [[str(r.path)] + list(r.group) + [r.metrics.get("seed"), r.status, r.reason]
            for r in records]
    return _csv_text(["path"] + list(keys) + ["seed", "status", "reason"], rows)


def _params_line(metrics: dict[str, Any]) -> str:
    p = run_params(metrics)
    return (f"Metric parameters (first run): fs = {p.fs_hz:g} Hz, nperseg = {p.nperseg}, "
            f"window = {p.window}, overlap = {p.overlap_frac:g}, detrend = {p.detrend}, "
            f"f_c = {p.cutoff_hz:g} Hz, decay band = {p.decay_band_hz[0]:g}–"
            f"{p.decay_band_hz[1]:g} Hz, evaluation window = last "
            f"{p.eval_window_frac:g} of each run, hold = {p.hold_s:g} s, target half "
            f"width = {p.target_half_width_m:g} m. Errors use the true ball position.")


def _cell(metric: str, s: Stat, total: int, scale: float) -> str:
    """A main-table cell: ``mean ± CI`` scaled; env steps as whole numbers; a value that is
    the same in every run (the training of a cached model) without its zero interval."""
    if s.mean is None:
        return _fmt(s, total)
    if metric == "train_env_steps":
        body = f"{s.mean:,.0f}" + (f" ± {s.ci_half:,.0f}" if s.ci_half else "")
        return body + (f" (n={s.n}/{total})" if s.n != total else "")
    half = None if s.ci_half is None or s.ci_half == 0 else s.ci_half * scale
    return _fmt(Stat(s.mean * scale, half, s.n), total)


@dataclass(frozen=True)
class Comparison:
    """The comparison of runs a report states: the runs, their groups and the metrics."""

    groups: Sequence[GroupSummary]
    keys: Sequence[str]
    """What the runs are grouped by."""
    names: Sequence[str]
    """The metrics tabulated."""
    records: Sequence[RunRecord]
    """Every run found, averaged or not."""
    confidence: float


@dataclass(frozen=True)
class ReportText:
    """What ``summary.md`` says besides the comparison."""

    command: str
    figures: Sequence[Path] = ()
    notes: Sequence[str] = ()
    curve_lines: Sequence[str] = ()
    """The learning curves' section (:mod:`.curves`)."""
    params_of: dict[str, Any] | None = None
    """The metrics of a run whose evaluation parameters the report states."""


def summary_md(cmp: Comparison, text: ReportText) -> str:
    """Text of ``summary.md``: the comparison of the runs (when there are any) — the main
    table (:data:`MAIN_COLUMNS`: the training each row had, then the paper's metrics), every
    metric, the verdicts, the runs not averaged — then the learning curves, the notes and the
    figures."""
    lines = ["# Comparison", "", f"Command: `{text.command}`", ""]
    if text.params_of:
        lines += [_params_line(text.params_of), ""]
    if cmp.records:
        pct = f"{cmp.confidence * 100:g} %"
        lines += [f"Runs found: {len(cmp.records)}; averaged: "
                  f"{sum(r.status == STATUS_OK for r in cmp.records)}. Grouped by: "
                  f"{', '.join(cmp.keys)}. Cells: mean ± half width of the {pct} Student-t "
                  f"confidence interval across runs (seeds); (n=k/N) when only k of the N runs "
                  f"have a value. Training: env steps (summed over all training plates) and "
                  f"wall time of the controller's training before the scored steps (0: none; "
                  f"the online BDM-SNN learns during them).", ""]
    if cmp.groups:
        lines += _table_lines(cmp)
    elif cmp.records:
        lines += ["No complete, readable run to average.", ""]
    if cmp.records:
        lines += _not_averaged_lines(cmp)
    lines += list(text.curve_lines)
    if text.notes:
        lines += ["## Notes", ""] + [f"- {n}" for n in text.notes] + [""]
    if text.figures:
        lines += ["## Figures", ""] + [f"![{f.stem}]({f.name})" for f in text.figures] + [""]
    return "\n".join(lines)


def _table_lines(cmp: Comparison) -> list[str]:
    """The main table, every metric and the verdicts."""
    main = [(m, head, scale) for m, head, scale in MAIN_COLUMNS if m in cmp.names]
    lines = ["## Table", "",
             "| group | runs | " + " | ".join(h for _, h, _ in main) + " |",
             "|---|---|" + "---|" * len(main)]
    for g in cmp.groups:
        cells = [_cell(m, g.stats[m], len(g.runs), scale) for m, _, scale in main]
        lines.append(f"| {g.label} | {g.n_found_label} | " + " | ".join(cells) + " |")
    lines += ["", "### Every metric", "",
              "| group | runs | " + " | ".join(cmp.names) + " |",
              "|---|---|" + "---|" * len(cmp.names)]
    for g in cmp.groups:
        cells = [_fmt(g.stats[m], len(g.runs)) for m in cmp.names]
        lines.append(f"| {g.label} | {len(g.runs)} | " + " | ".join(cells) + " |")
    lines += ["", "## Verdicts", ""]
    lines += [f"- {verdict(m, cmp.groups)}" for m in cmp.names if m not in NO_VERDICT]
    return lines + [""]


def _not_averaged_lines(cmp: Comparison) -> list[str]:
    """The runs found but not averaged, with why."""
    bad = [r for r in cmp.records if r.status != STATUS_OK]
    lines = ["## Runs not averaged", ""]
    if bad:
        lines += [f"- `{r.path}` ({group_label(cmp.keys, r.group) if r.group else '?'}): "
                  f"{r.status} — {r.reason}" for r in bad]
    else:
        lines.append("None: every run found was complete and readable.")
    return lines + [""]


DEFAULT_PLANT_KIND = "plate"
"""The plant kind of a run whose ``metrics.json`` names none (written before runs named it)."""


def _seed_order(rec: RunRecord) -> tuple[float, str, str]:
    """Sort key: numeric seeds in numeric order, then others, then by path."""
    seed = rec.metrics.get("seed")
    if isinstance(seed, (int, float)) and not isinstance(seed, bool):
        return (float(seed), str(seed), str(rec.path))
    return (math.inf, str(seed), str(rec.path))


def _trajectory(rec: RunRecord) -> dict[str, np.ndarray]:
    """The trajectory of an averaged run (:func:`load_run` reads one for every ``ok`` run)."""
    if rec.trajectory is None:
        raise ValueError(f"{rec.path} has no trajectory (status {rec.status!r})")
    return rec.trajectory


def _figures(out: Path, groups: Sequence[GroupSummary]) -> tuple[list[Path], list[str]]:
    """The overlay figures of the groups' plant kind (its :meth:`comparison_figures`): a
    representative run per group, and each group's mean PSD; groups of another kind than the
    first group's are named in a note and left out of the figures."""
    if not groups:
        return [], []
    kinds = [str(g.runs[0].metrics.get("plant_kind", DEFAULT_PLANT_KIND)) for g in groups]
    kind = PLANTS.get(kinds[0])
    draw = getattr(kind, "comparison_figures", None)
    notes = [f"{g.label}: a {k} plant's runs, not drawn beside the {kinds[0]} plant's"
             for g, k in zip(groups, kinds) if k != kinds[0]]
    if draw is None:
        return [], notes + [f"the {kinds[0]} plant has no comparison figures"]
    drawn = []
    for g, k in zip(groups, kinds):
        if k != kinds[0]:
            continue
        rep = min(g.runs, key=_seed_order)
        drawn.append(ComparedGroup(
            label=g.label, representative=(f"{g.label} (seed {rep.metrics.get('seed')})",
                                           _trajectory(rep)),
            runs=[(r.path, _trajectory(r), r.metrics) for r in g.runs]))
    figures, more = draw(out, drawn)
    return figures, notes + more


def _param_notes(records: Sequence[RunRecord]) -> list[str]:
    """Warn when the averaged runs were scored with different metric parameters."""
    seen: dict[str, list[str]] = {}
    for r in records:
        if r.status == STATUS_OK:
            key = repr(sorted(run_params(r.metrics).to_dict().items()))
            seen.setdefault(key, []).append(r.path.name)
    if len(seen) < 2:
        return []
    parts = [f"{len(v)} run(s) (e.g. {v[0]}) with {k}" for k, v in seen.items()]
    return ["WARNING: the runs were scored with different metric parameters, so their numbers "
            "are not comparable: " + "; ".join(parts)]


def compare(paths: Sequence[Path], out: Path, group_by: Sequence[str] = (),
            confidence: float = CONFIDENCE, command: str = "snnctl-compare"
            ) -> tuple[list[GroupSummary], list[RunRecord]]:
    """Find, read, group and summarise runs; write the report into ``out``.

    Returns (groups, all run records). Raises ``ValueError`` when no run folder is found.
    """
    keys = [BASE_GROUP_KEY] + [k for k in dict.fromkeys(group_by) if k != BASE_GROUP_KEY]
    dirs, job_dirs = discover(paths)
    if not dirs and not job_dirs:
        raise ValueError(f"no run folder (with {METRICS_FILE}, {TRAJECTORY_FILE} or "
                         f"{HYDRA_DIR}/) or learning-curve job ({curves.LEARNING_CURVE_FILE}) "
                         f"under {[str(p) for p in paths]}")
    records = [load_run(d) for d in dirs]
    groups, names = summarise(records, keys, confidence)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    figures, notes = _figures(out, groups)
    jobs = [curves.load_job(d) for d in job_dirs]
    curve_runs = [r for j in jobs for r in j.evals.values()]
    notes = _param_notes(records + curve_runs) + notes
    rows = comparison_rows(groups, keys, names)
    csv_keys = list(keys) if records else []
    csv_names = list(names)
    curve_lines: list[str] = []
    if jobs:
        points, point_names, summaries, figure = curves.curve_report(jobs, out, confidence)
        rows += curves.csv_rows(points, point_names)
        csv_keys += [k for k in (BASE_GROUP_KEY, "plant", "budget") if k not in csv_keys]
        csv_names += [m for m in point_names if m not in csv_names]
        curve_lines = curves.markdown(jobs, points, summaries, figure, confidence)
        atomic_write_text(out / "training.csv", _csv_dicts(curves.training_csv_rows(summaries)))
        atomic_write_text(out / "curve_runs.csv", _csv_dicts([
            {"path": str(r.path), "controller": j.controller, "plant": j.plant,
             "train_seed": j.train_seed, "budget": b, "seed": s, "status": r.status,
             "reason": r.reason} for j in jobs for (b, s), r in sorted(j.evals.items())]))
    first_ok = next((r.metrics for r in records + curve_runs if r.status == STATUS_OK), None)
    atomic_write_text(out / "summary.csv", summary_csv(rows, csv_keys, csv_names))
    if records:
        atomic_write_text(out / "runs.csv", runs_csv(records, keys))
    atomic_write_text(out / "summary.md", summary_md(
        Comparison(groups, keys, names, records, confidence),
        ReportText(command, figures, notes, curve_lines, first_ok)))
    return groups, records + curve_runs
