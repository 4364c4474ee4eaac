"""Compare runs: ``snnctl-compare RUN_OR_SWEEP_DIR... --out DIR [--group-by KEY ...]``.

A run folder is any folder holding ``metrics.json``; each argument is a run folder or is
searched recursively for them (a Hydra sweep folder). Folders that look like runs (a
``.hydra/`` or ``trajectory.csv``) but have no ``metrics.json`` are reported as failed.

Runs are grouped by ``controller`` and by every ``--group-by`` key, looked up first among the
keys of ``metrics.json`` (e.g. ``mode``) and then among the Hydra overrides of
``.hydra/overrides.yaml`` (``env.turbulence_rate_hz=0.5`` gives key ``env.turbulence_rate_hz``;
a key also matches an override by its last dotted parts, e.g. ``turbulence_rate_hz``).

Only complete runs (``completed: true``) whose ``metrics.json`` and ``trajectory.csv`` both
read are averaged; every other run is listed in ``summary.md`` and ``runs.csv`` with why.

Written into ``--out``:

- ``summary.csv``: one row per group; group keys, ``n_runs``, then per metric the columns
  ``<metric>`` (mean across runs), ``<metric>_ci95`` (half width of the 95 % Student-t
  confidence interval of the mean; empty for a single run) and ``<metric>_n`` (runs with a
  value: e.g. ``time_to_target_s`` is null for a run that never held the target). Full
  precision.
- ``summary.md``: the same table as ``mean ± CI``, a verdict per metric (which group is lowest,
  or highest for :data:`~snnctl.evaluation.metrics.HIGHER_IS_BETTER`, and whether the
  intervals overlap), the runs not averaged, and the figures.
- ``runs.csv``: every run found, its group, status and reason.
- The figures of :data:`snnctl.evaluation.plots.FIGURE_FILES`: time-domain figures show one
  representative run per group (its lowest seed); the PSD figure shows, per group, the mean
  of its runs' Welch PSDs (evaluation window), log-log, with f_c marked.
"""

from __future__ import annotations

import argparse
import csv
import io
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
from scipy import stats

from ..io import atomic_write_text
from .metrics import HIGHER_IS_BETTER, NON_METRIC_KEYS, REQUIRED_METRIC_KEYS
from .plots import psd_for_plot, run_params, write_overlay_figures
from .runfiles import HYDRA_DIR, METRICS_FILE, TRAJECTORY_FILE, read_metrics_json, \
    read_trajectory_csv

CONFIDENCE = 0.95
"""Confidence level of the intervals of the mean across seeds (Student t)."""
BASE_GROUP_KEY = "controller"
"""Runs are always grouped by this metrics key first."""
MISSING_VALUE = "n/a"
"""Group value of a run that lacks a group-by key."""
OVERRIDES_FILE = "overrides.yaml"
"""Hydra's list of command-line overrides inside ``.hydra/``."""
SKIP_DIRS = (HYDRA_DIR, "plots", "tb")
"""Sub-folders never searched for runs."""
STATUS_OK, STATUS_INCOMPLETE, STATUS_FAILED = "ok", "incomplete", "failed"
"""Run statuses: averaged; interrupted (``completed: false``); unreadable or missing files."""


@dataclass
class RunRecord:
    """One run folder as found by the comparison."""

    path: Path
    status: str
    reason: str = ""
    metrics: Dict[str, Any] = field(default_factory=dict)
    overrides: Dict[str, str] = field(default_factory=dict)
    trajectory: Optional[Dict[str, np.ndarray]] = None
    group: Tuple[str, ...] = ()


@dataclass
class Stat:
    """Mean across runs with the half width of its confidence interval; n runs had a value."""

    mean: Optional[float]
    ci_half: Optional[float]
    n: int


@dataclass
class GroupSummary:
    """Statistics of one group of runs."""

    group: Tuple[str, ...]
    label: str
    runs: List[RunRecord]
    stats: Dict[str, Stat]


# ----------------------------------------------------------------------------------------
# finding and reading runs
def _is_candidate(d: Path) -> bool:
    return ((d / METRICS_FILE).is_file() or (d / TRAJECTORY_FILE).is_file()
            or (d / HYDRA_DIR).is_dir())


def find_run_dirs(paths: Sequence[Path]) -> List[Path]:
    """Run folders under ``paths`` (each a run folder or searched recursively), sorted, unique.

    Raises ``ValueError`` for a path that does not exist or is not a folder.
    """
    found: Dict[Path, None] = {}
    for p in paths:
        p = Path(p)
        if not p.is_dir():
            raise ValueError(f"{p} is not a folder (give run or sweep folders)")
        stack = [p]
        while stack:
            d = stack.pop()
            if _is_candidate(d):
                found[d.resolve()] = None
                continue
            for child in sorted(d.iterdir()):
                if child.is_dir() and child.name not in SKIP_DIRS:
                    stack.append(child)
    return sorted(found)


def _unquote(s: str) -> str:
    s = s.strip()
    if len(s) >= 2 and s[0] == s[-1] == "'":
        return s[1:-1].replace("''", "'")
    if len(s) >= 2 and s[0] == s[-1] == '"':
        return s[1:-1].replace('\\"', '"').replace("\\\\", "\\")
    return s


def read_overrides(run_dir: Path) -> Dict[str, str]:
    """``{key: value}`` of the Hydra overrides of a run (``{}`` without the file).

    Hydra writes ``.hydra/overrides.yaml`` as a YAML list of ``key=value`` strings; the
    prefixes ``+``, ``++`` and ``~`` are dropped from the key.
    """
    path = Path(run_dir) / HYDRA_DIR / OVERRIDES_FILE
    if not path.is_file():
        return {}
    out: Dict[str, str] = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        line = line.strip()
        if not line.startswith("- "):
            continue
        item = _unquote(line[2:])
        key, sep, value = item.partition("=")
        if not sep:
            continue
        out[key.lstrip("+~")] = _unquote(value)
    return out


def load_run(run_dir: Path) -> RunRecord:
    """Read one run folder; the status says whether it can be averaged and why not."""
    run_dir = Path(run_dir)
    rec = RunRecord(path=run_dir, status=STATUS_FAILED)
    try:
        rec.overrides = read_overrides(run_dir)
    except (OSError, UnicodeDecodeError) as exc:
        rec.reason = f"unreadable {HYDRA_DIR}/{OVERRIDES_FILE}: {exc}"
        return rec
    if not (run_dir / METRICS_FILE).is_file():
        rec.reason = f"no {METRICS_FILE} (run failed or still running)"
        return rec
    try:
        rec.metrics = read_metrics_json(run_dir / METRICS_FILE)
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        rec.reason = f"unreadable {METRICS_FILE}: {exc}"
        return rec
    if rec.metrics.get("completed") is not True:
        rec.status = STATUS_INCOMPLETE
        rec.reason = f"completed={rec.metrics.get('completed')!r} (interrupted run)"
        if rec.metrics.get("error"):
            rec.reason += f": {rec.metrics['error']}"
        return rec
    try:
        rec.trajectory = read_trajectory_csv(run_dir / TRAJECTORY_FILE)
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        rec.reason = f"unreadable {TRAJECTORY_FILE}: {exc}"
        return rec
    rec.status = STATUS_OK
    return rec


def lookup(rec: RunRecord, key: str) -> str:
    """Value of a group-by key for a run: metrics key, else Hydra override (exact, then by
    dotted suffix when unique), else :data:`MISSING_VALUE`."""
    if key in rec.metrics and not isinstance(rec.metrics[key], (dict, list)):
        return str(rec.metrics[key])
    if key in rec.overrides:
        return rec.overrides[key]
    matches = [k for k in rec.overrides if k.endswith("." + key)]
    if len(matches) == 1:
        return rec.overrides[matches[0]]
    return MISSING_VALUE


def group_label(keys: Sequence[str], values: Sequence[str]) -> str:
    """Human label of a group: the controller, then ``key=value`` of the other keys."""
    parts = [values[0]] + [f"{k}={v}" for k, v in zip(keys[1:], values[1:])]
    return ", ".join(parts)


# ----------------------------------------------------------------------------------------
# statistics
def mean_ci(values: Sequence[float], confidence: float) -> Stat:
    """Mean and half width of the Student-t confidence interval of the mean.

    ``None`` entries and non-finite values are left out (``n`` counts the rest); the half width
    is ``None`` with fewer than 2 values, the mean ``None`` with none.
    """
    if not 0 < confidence < 1:
        raise ValueError(f"confidence={confidence!r} must be in (0, 1)")
    v = np.array([float(x) for x in values if x is not None and math.isfinite(float(x))])
    n = int(v.size)
    if n == 0:
        return Stat(None, None, 0)
    mean = float(v.mean())
    if n < 2:
        return Stat(mean, None, n)
    t = float(stats.t.ppf(0.5 + confidence / 2, df=n - 1))
    return Stat(mean, t * float(v.std(ddof=1)) / math.sqrt(n), n)


def _is_metric_value(v: Any) -> bool:
    return v is None or (isinstance(v, (int, float)) and not isinstance(v, bool))


def metric_names(records: Sequence[RunRecord]) -> List[str]:
    """Metrics to tabulate: numeric (or null) keys of the runs' metrics, excluding run
    descriptors (:data:`~snnctl.evaluation.metrics.NON_METRIC_KEYS`); required keys first."""
    names = set()
    for rec in records:
        for k, v in rec.metrics.items():
            if k not in NON_METRIC_KEYS and _is_metric_value(v):
                names.add(k)
    first = [k for k in REQUIRED_METRIC_KEYS if k in names]
    return first + sorted(names - set(first))


def summarise(records: Sequence[RunRecord], keys: Sequence[str], confidence: float
              ) -> Tuple[List[GroupSummary], List[str]]:
    """Group the ok runs by ``keys`` and compute each metric's mean and CI per group.

    Sets each record's ``group``. Returns (groups sorted by label, metric names).
    """
    for rec in records:
        rec.group = tuple(lookup(rec, k) for k in keys)
    ok = [r for r in records if r.status == STATUS_OK]
    names = metric_names(ok)
    by_group: Dict[Tuple[str, ...], List[RunRecord]] = {}
    for rec in ok:
        by_group.setdefault(rec.group, []).append(rec)
    groups = []
    for g, runs in by_group.items():
        st = {m: mean_ci([r.metrics.get(m) if _is_metric_value(r.metrics.get(m)) else None
                          for r in runs], confidence) for m in names}
        groups.append(GroupSummary(g, group_label(keys, g), runs, st))
    groups.sort(key=lambda s: s.label)
    return groups, names


def _interval(s: Stat) -> Optional[Tuple[float, float]]:
    if s.mean is None or s.ci_half is None:
        return None
    return s.mean - s.ci_half, s.mean + s.ci_half


def verdict(metric: str, groups: Sequence[GroupSummary]) -> str:
    """One line: which group has the best mean (the lowest, the highest for a metric in
    :data:`~snnctl.evaluation.metrics.HIGHER_IS_BETTER`) and whether the intervals overlap."""
    have = [g for g in groups if g.stats[metric].mean is not None]
    if len(have) < 2:
        return f"**{metric}**: fewer than two groups have a value; no comparison."
    higher = metric in HIGHER_IS_BETTER
    have.sort(key=lambda g: g.stats[metric].mean, reverse=higher)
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


def _fmt(s: Stat, total: Optional[int] = None) -> str:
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


def summary_csv(groups: Sequence[GroupSummary], keys: Sequence[str], names: Sequence[str]
                ) -> str:
    """Text of ``summary.csv`` (see the module docstring)."""
    header = list(keys) + ["n_runs"]
    for m in names:
        header += [m, f"{m}_ci95", f"{m}_n"]
    rows = []
    for g in groups:
        row: List[Any] = list(g.group) + [len(g.runs)]
        for m in names:
            s = g.stats[m]
            row += [s.mean, s.ci_half, s.n]
        rows.append(row)
    return _csv_text(header, rows)


def runs_csv(records: Sequence[RunRecord], keys: Sequence[str]) -> str:
    """Text of ``runs.csv``: path, group keys, seed, status, reason of every run found."""
    rows = [[str(r.path)] + list(r.group) + [r.metrics.get("seed"), r.status, r.reason]
            for r in records]
    return _csv_text(["path"] + list(keys) + ["seed", "status", "reason"], rows)


def summary_md(groups: Sequence[GroupSummary], keys: Sequence[str], names: Sequence[str],
               records: Sequence[RunRecord], figures: Sequence[Path], confidence: float,
               command: str, notes: Sequence[str]) -> str:
    """Text of ``summary.md``."""
    pct = f"{confidence * 100:g} %"
    lines = ["# Comparison", "", f"Command: `{command}`", "",
             f"Runs found: {len(records)}; averaged: "
             f"{sum(r.status == STATUS_OK for r in records)}. Grouped by: "
             f"{', '.join(keys)}. Cells: mean ± half width of the {pct} Student-t confidence "
             f"interval across runs (seeds); (n=k/N) when only k of the N runs have a value.",
             ""]
    if groups:
        p = run_params(groups[0].runs[0].metrics)
        lines += [f"Metric parameters (first run): fs = {p.fs_hz:g} Hz, nperseg = {p.nperseg}, "
                  f"window = {p.window}, overlap = {p.overlap_frac:g}, detrend = {p.detrend}, "
                  f"f_c = {p.cutoff_hz:g} Hz, decay band = {p.decay_band_hz[0]:g}–"
                  f"{p.decay_band_hz[1]:g} Hz, evaluation window = last "
                  f"{p.eval_window_frac:g} of each run, hold = {p.hold_s:g} s, target half "
                  f"width = {p.target_half_width_m:g} m. Errors use the true ball position.",
                  ""]
        lines += ["## Table", "",
                  "| group | runs | " + " | ".join(names) + " |",
                  "|---|---|" + "---|" * len(names)]
        for g in groups:
            cells = [_fmt(g.stats[m], len(g.runs)) for m in names]
            lines.append(f"| {g.label} | {len(g.runs)} | " + " | ".join(cells) + " |")
        lines += ["", "## Verdicts", ""]
        lines += [f"- {verdict(m, groups)}" for m in names]
        lines.append("")
    else:
        lines += ["No complete, readable run to average.", ""]
    bad = [r for r in records if r.status != STATUS_OK]
    lines += ["## Runs not averaged", ""]
    if bad:
        lines += [f"- `{r.path}` ({group_label(keys, r.group) if r.group else '?'}): "
                  f"{r.status} — {r.reason}" for r in bad]
    else:
        lines.append("None: every run found was complete and readable.")
    lines.append("")
    if notes:
        lines += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]
    if figures:
        lines += ["## Figures", ""] + [f"![{f.stem}]({f.name})" for f in figures] + [""]
    return "\n".join(lines)


def _seed_order(rec: RunRecord) -> Tuple[float, str, str]:
    """Sort key: numeric seeds in numeric order, then others, then by path."""
    seed = rec.metrics.get("seed")
    numeric = isinstance(seed, (int, float)) and not isinstance(seed, bool)
    return (float(seed) if numeric else math.inf, str(seed), str(rec.path))


def _figures(out: Path, groups: Sequence[GroupSummary]) -> Tuple[List[Path], List[str]]:
    """Overlay figures: a representative run per group, and each group's mean PSD."""
    notes: List[str] = []
    if not groups:
        return [], notes
    runs, spectra = [], []
    for g in groups:
        rep = min(g.runs, key=_seed_order)
        runs.append((f"{g.label} (seed {rep.metrics.get('seed')})", rep.trajectory))
        params = run_params(g.runs[0].metrics)
        psds, f_ref = [], None
        for r in g.runs:
            try:
                f, p, used = psd_for_plot(r.trajectory, run_params(r.metrics))
            except ValueError as exc:
                notes.append(f"PSD of {r.path} not drawn: {exc}")
                continue
            if f_ref is None:
                f_ref = f
            if f.shape != f_ref.shape or not np.allclose(f, f_ref):
                notes.append(f"PSD of {r.path} not averaged into {g.label}: different "
                             f"frequency grid (nperseg {used})")
                continue
            if used != params.nperseg:
                notes.append(f"PSD of {r.path} uses nperseg={used} (run shorter than "
                             f"{params.nperseg})")
            psds.append(p)
        if psds:
            spectra.append((f"{g.label} (mean of {len(psds)})", f_ref, np.mean(psds, axis=0)))
    params = run_params(groups[0].runs[0].metrics)
    return write_overlay_figures(out, runs, spectra, params), notes


def _param_notes(records: Sequence[RunRecord]) -> List[str]:
    """Warn when the averaged runs were scored with different metric parameters."""
    seen: Dict[str, List[str]] = {}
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
            ) -> Tuple[List[GroupSummary], List[RunRecord]]:
    """Find, read, group and summarise runs; write the report into ``out``.

    Returns (groups, all run records). Raises ``ValueError`` when no run folder is found.
    """
    keys = [BASE_GROUP_KEY] + [k for k in dict.fromkeys(group_by) if k != BASE_GROUP_KEY]
    dirs = find_run_dirs(paths)
    if not dirs:
        raise ValueError(f"no run folder (with {METRICS_FILE}, {TRAJECTORY_FILE} or "
                         f"{HYDRA_DIR}/) under {[str(p) for p in paths]}")
    records = [load_run(d) for d in dirs]
    groups, names = summarise(records, keys, confidence)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    figures, notes = _figures(out, groups)
    notes = _param_notes(records) + notes
    atomic_write_text(out / "summary.csv", summary_csv(groups, keys, names))
    atomic_write_text(out / "runs.csv", runs_csv(records, keys))
    atomic_write_text(out / "summary.md", summary_md(groups, keys, names, records, figures,
                                                     confidence, command, notes))
    return groups, records


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface of ``snnctl-compare``."""
    ap = argparse.ArgumentParser(
        prog="snnctl-compare",
        description="Compare run folders: mean ± CI table, verdicts and figures per group.")
    ap.add_argument("paths", nargs="+", type=Path, metavar="RUN_OR_SWEEP_DIR",
                    help="run folders (with metrics.json) or folders searched recursively")
    ap.add_argument("--out", required=True, type=Path, metavar="DIR",
                    help="output folder (summary.md, summary.csv, runs.csv, figures)")
    ap.add_argument("--group-by", nargs="+", action="extend", default=[], metavar="KEY",
                    help="extra grouping keys: a metrics.json key or a Hydra override key "
                         "(always grouped by controller first)")
    ap.add_argument("--confidence", type=float, default=CONFIDENCE,
                    help=f"confidence level of the intervals (default {CONFIDENCE})")
    return ap


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of ``snnctl-compare``; returns 0 if at least one run was averaged, else 1."""
    args = build_parser().parse_args(argv)
    command = "snnctl-compare " + " ".join(sys.argv[1:] if argv is None else list(argv))
    try:
        groups, records = compare(args.paths, args.out, args.group_by, args.confidence,
                                  command)
    except ValueError as exc:
        print(f"snnctl-compare: error: {exc}", file=sys.stderr)
        return 1
    n_ok = sum(r.status == STATUS_OK for r in records)
    print(f"{len(records)} run(s) found, {n_ok} averaged in {len(groups)} group(s); "
          f"report: {Path(args.out) / 'summary.md'}")
    for r in records:
        if r.status != STATUS_OK:
            print(f"  not averaged: {r.path}: {r.status}: {r.reason}")
    return 0 if n_ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
