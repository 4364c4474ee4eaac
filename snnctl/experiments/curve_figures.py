"""The learning-curve figure of a comparison report (:mod:`snnctl.experiments.curves`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from snnctl.common.figures import save_figure

CURVE_WIDTH_PER_PLATE_IN = 5.0
"""Width of one plate's column of the figure, inches."""
CURVE_HEIGHT_IN = 8.5
"""Height of the figure, inches."""


def figure_curves(points: Sequence[Any], target_frac: float, plants: Sequence[str],
                  rows: Mapping[str, tuple[str, float]], fraction_metric: str) -> Figure:
    """Log-x curves: one row per metric of ``rows`` (metric -> (y label, scale)), one column
    per plate of ``plants``; a line per method through its points' means (x: mean training
    env steps), a band of the CI. ``points`` are :class:`snnctl.experiments.curves.
    CurvePoint` s; the row of ``fraction_metric`` (time in target) marks ``target_frac``."""
    methods = sorted({p.controller for p in points})
    fig = Figure(figsize=(CURVE_WIDTH_PER_PLATE_IN * max(1, len(plants)), CURVE_HEIGHT_IN))
    axes = fig.subplots(len(rows), max(1, len(plants)), squeeze=False,
                        sharex="col")
    colors = {m: f"C{i}" for i, m in enumerate(methods)}
    for c, plant in enumerate(plants):
        for r, metric in enumerate(rows):
            ax = axes[r][c]
            label, scale = rows[metric]
            for m in methods:
                pts = sorted((p for p in points if (p.controller, p.plant) == (m, plant)
                              and p.stats[metric].mean is not None), key=lambda p: p.budget)
                if not pts:
                    continue
                x = np.array([_curve_x(p) for p in pts])
                y = np.array([p.stats[metric].mean for p in pts]) * scale
                half = np.array([p.stats[metric].ci_half or 0.0 for p in pts]) * scale
                seeds = max(len(p.per_seed) for p in pts)
                ax.plot(x, y, "o-", color=colors[m], lw=1.2, ms=4,
                        label=f"{m} (n = {seeds} training seed{'s' if seeds != 1 else ''})")
                if (half > 0).any():
                    ax.fill_between(x, y - half, y + half, color=colors[m], alpha=0.2, lw=0)
            if metric == fraction_metric:
                ax.axhline(target_frac, color="k", ls="--", lw=0.8,
                           label=f"{target_frac:g} in target")
                ax.set_ylim(-0.02, 1.02)
            else:
                ax.set_ylim(bottom=0.0)
            ax.set_xscale("log")
            ax.grid(True, which="both", lw=0.3)
            if c == 0:
                ax.set_ylabel(label)
            if r == 0:
                ax.set_title(f"plate: {plant}")
                ax.legend(fontsize=7, loc="best")
        axes[-1][c].set_xlabel("training env steps (all plates)")
    fig.suptitle("Learning curves: mean over training seeds, band = 95 % CI")
    fig.tight_layout()
    return fig


def _curve_x(p: Any) -> float:
    """A point's x: its mean training env steps (the budget without a record)."""
    s = p.stats.get("train_env_steps")
    return float(s.mean) if s is not None and s.mean is not None else float(p.budget)


def write_curves(path: Path, points: Sequence[Any], target_frac: float, plants: Sequence[str],
                 rows: Mapping[str, tuple[str, float]], fraction_metric: str) -> Path:
    """:func:`figure_curves` written as a PNG to ``path``; returns the path."""
    return save_figure(figure_curves(points, target_frac, plants, rows, fraction_metric), path)
