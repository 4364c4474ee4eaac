"""The statistics of a report: the mean over runs (or training seeds) with its Student-t
confidence interval, which metrics a set of runs has, and their ``summary.csv`` columns."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import stats

from snnctl.experiments.records import RunRecord
from snnctl.metrics import NON_METRIC_KEYS, REQUIRED_METRIC_KEYS

TRAINING_KEYS = ("train_env_steps", "train_wall_s")
"""Metrics keys stating the training a run's controller had (:func:`snnctl.experiments.training.
run_meta`): tabulated first, no verdict."""

@dataclass
class Stat:
    """Mean across runs with the half width of its confidence interval; n runs had a value."""

    mean: float | None
    ci_half: float | None
    n: int


def mean_ci(values: Sequence[float | None], confidence: float) -> Stat:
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


def is_metric_value(v: Any) -> bool:
    return v is None or (isinstance(v, (int, float)) and not isinstance(v, bool))


def metric_names(records: Sequence[RunRecord]) -> list[str]:
    """Metrics to tabulate: numeric (or null) keys of the runs' metrics, excluding run
    descriptors (:data:`~snnctl.metrics.NON_METRIC_KEYS`); required keys first."""
    names = set()
    for rec in records:
        for k, v in rec.metrics.items():
            if k not in NON_METRIC_KEYS and is_metric_value(v):
                names.add(k)
    first = [k for k in TRAINING_KEYS + REQUIRED_METRIC_KEYS if k in names]
    return first + sorted(names - set(first))


def stat_columns(stats: Mapping[str, Stat], names: Sequence[str]) -> dict[str, Any]:
    """The metric columns of a ``summary.csv`` row: per metric ``<metric>`` (the mean),
    ``<metric>_ci95`` (the CI half width) and ``<metric>_n`` (values), in ``names`` order."""
    row: dict[str, Any] = {}
    for m in names:
        s = stats[m]
        row[m], row[f"{m}_ci95"], row[f"{m}_n"] = s.mean, s.ci_half, s.n
    return row
