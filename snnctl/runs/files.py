"""File formats of a run folder (issue 4): ``trajectory.csv`` and ``metrics.json``.

Used by the runner (which writes them) and by the comparison (which reads them). Both writers
are atomic (:mod:`snnctl.common.io`): a reader never sees a half-written file.

``trajectory.csv``: one header line with the column names, then one row per control step.
The standard columns (:data:`TRAJECTORY_COLUMNS`) come first in that order, then any extra
columns the writer was given, sorted by name. Floats are written with 17 significant digits
(they read back bit for bit); integer columns as integers; ``in_target`` as 0/1.

Column meanings (units in the names): ``step`` control step index; ``t_s`` plant time after
the step; ``x_m``, ``y_m`` the ball's *measured* position (what the controller saw);
``true_x_m``, ``true_y_m`` its *true* position (what the metrics use); ``vx_m_s``, ``vy_m_s``
the observed velocity; ``target_x_m``, ``target_y_m`` the set point; ``tilt_cmd_x_rad``,
``tilt_cmd_y_rad`` the commanded tilt; ``state_x``, ``state_y`` the per-axis discrete state;
``action_x``, ``action_y`` the controller's action (fraction of max tilt, in [-1, 1]);
``reward_x``, ``reward_y`` the per-axis reward; ``in_target`` both axes within the target
region (true position); ``decision_us`` wall time of the controller's decision, µs.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from snnctl.common.io import PathLike, atomic_write_json, atomic_write_text
from snnctl.metrics import META_KEYS, REQUIRED_METRIC_KEYS, MetricsParams, compute_metrics

TRAJECTORY_FILE = "trajectory.csv"
"""Name of the per-step trajectory file in a run folder."""
METRICS_FILE = "metrics.json"
"""Name of the metrics file in a run folder (its presence makes a folder a run folder)."""
PLOTS_DIR = "plots"
"""Name of the per-run figure folder."""
HYDRA_DIR = ".hydra"
"""Hydra's record of the config and overrides in a run folder."""

TRAJECTORY_COLUMNS = (
    "step", "t_s", "x_m", "y_m", "true_x_m", "true_y_m", "vx_m_s", "vy_m_s",
    "target_x_m", "target_y_m", "tilt_cmd_x_rad", "tilt_cmd_y_rad", "state_x", "state_y",
    "action_x", "action_y", "reward_x", "reward_y", "in_target", "decision_us",
)
"""Standard columns of a plate run's ``trajectory.csv``, in file order."""
CARTPOLE_COLUMNS = ("step", "x_m", "x_dot_m_s", "theta_rad", "theta_dot_rad_s", "state",
                    "action", "reward", "done", "decision_us")
"""Standard columns of a CartPole run's (:class:`snnctl.plants.CartPolePlant`): the
observation after the step, the box the controller saw before it, the env's action and
reward, and whether the episode ended (terminated or truncated)."""
INT_COLUMNS = ("step", "state_x", "state_y", "state", "action")
"""Columns stored as integers."""
BOOL_COLUMNS = ("in_target", "done")
"""Columns stored as 0/1 and read back as bool."""
CARTPOLE_METRIC_KEYS = ("episodes", "episode_returns", "solved_at_episode",
                        "env_steps_to_solve", "decision_us_p50", "decision_us_p99", "steps",
                        "seed", "controller", "mode", "completed")
"""Keys every CartPole run's ``metrics.json`` has."""
FLOAT_FORMAT = "%.17g"
"""printf format of float cells: 17 significant digits round-trip an IEEE double exactly."""


def _column_array(name: str, values: Any) -> np.ndarray:
    a = np.asarray(values)
    if a.ndim != 1:
        raise ValueError(f"column {name!r} must be 1-D (N,); got shape {a.shape}")
    if name in BOOL_COLUMNS:
        if a.dtype != bool and not np.isin(a, (0, 1)).all():
            raise ValueError(f"column {name!r} must hold booleans (or 0/1)")
        return a.astype(bool)
    if name in INT_COLUMNS:
        if a.dtype.kind not in "iu" and a.size and not np.all(np.equal(np.mod(a, 1), 0)):
            raise ValueError(f"column {name!r} must hold integers")
        return a.astype(np.int64)
    if a.dtype.kind not in "biuf":
        raise ValueError(f"column {name!r} must be numeric; got dtype {a.dtype}")
    return a.astype(np.float64)


def _format(name: str, a: np.ndarray) -> np.ndarray:
    if name in BOOL_COLUMNS:
        return np.where(a, "1", "0")
    if name in INT_COLUMNS:
        return a.astype(str)
    return np.char.mod(FLOAT_FORMAT, a)


def write_trajectory_csv(path: PathLike, columns: Mapping[str, Any],
                         required: tuple[str, ...] = TRAJECTORY_COLUMNS) -> Path:
    """Write ``trajectory.csv`` atomically from a dict of equal-length 1-D columns.

    Every name of ``required`` (the plate's :data:`TRAJECTORY_COLUMNS` by default) must be
    present and comes first; extra numeric columns are written after them, sorted by name.
    Raises ``ValueError`` naming a missing, malformed or wrong-length column. Returns the
    path.
    """
    missing = [c for c in required if c not in columns]
    if missing:
        raise ValueError(f"trajectory lacks column(s) {missing}; required: {list(required)}")
    for name in columns:
        if not isinstance(name, str) or not name or any(ch in name for ch in ',\n\r"'):
            raise ValueError(f"column name {name!r} must be a non-empty string without "
                             f"commas, quotes or newlines")
    names = list(required) + sorted(set(columns) - set(required))
    arrays = {n: _column_array(n, columns[n]) for n in names}
    lengths = {n: a.shape[0] for n, a in arrays.items()}
    if len(set(lengths.values())) != 1:
        raise ValueError(f"trajectory columns have unequal lengths: {lengths}")
    n_rows = lengths[names[0]]
    lines = [",".join(names)]
    if n_rows:
        cells = [_format(n, arrays[n]) for n in names]
        table = np.stack(cells, axis=1)
        lines.extend(",".join(row) for row in table.tolist())
    return atomic_write_text(path, "\n".join(lines) + "\n")


def read_trajectory_csv(path: PathLike, required: tuple[str, ...] = TRAJECTORY_COLUMNS
                        ) -> dict[str, np.ndarray]:
    """Read ``trajectory.csv`` into ``{column: (N,) array}`` (file column order).

    Integer columns come back as int64, boolean ones as bool, the rest as float64. Raises
    ``ValueError`` for a missing ``required`` column (the plate's by default), a ragged row or
    a non-numeric cell, and ``FileNotFoundError`` if the file does not exist.
    """
    path = Path(path)
    text = path.read_text(encoding="utf-8")
    rows = list(csv.reader(io.StringIO(text)))
    if not rows:
        raise ValueError(f"{path}: empty file (no header)")
    header = rows[0]
    missing = [c for c in required if c not in header]
    if missing:
        raise ValueError(f"{path}: header lacks column(s) {missing}")
    if len(set(header)) != len(header):
        raise ValueError(f"{path}: duplicate column names in header {header}")
    body = [r for r in rows[1:] if r]
    for i, r in enumerate(body):
        if len(r) != len(header):
            raise ValueError(f"{path}: row {i + 2} has {len(r)} cells, header has "
                             f"{len(header)}")
    try:
        table = np.array(body, dtype=np.float64).reshape(len(body), len(header))
    except ValueError as exc:
        raise ValueError(f"{path}: non-numeric cell ({exc})") from None
    out: dict[str, np.ndarray] = {}
    for k, name in enumerate(header):
        col = table[:, k]
        if name in BOOL_COLUMNS:
            out[name] = col != 0
        elif name in INT_COLUMNS:
            out[name] = col.astype(np.int64)
        else:
            out[name] = col
    return out


def _sanitise(obj: Any) -> Any:
    """JSON-able copy: NaN/inf -> None, numpy scalars/arrays -> Python, tuples -> lists."""
    if isinstance(obj, Mapping):
        return {str(k): _sanitise(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_sanitise(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _sanitise(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_metrics_json(path: PathLike, metrics: Mapping[str, Any],
                       required: tuple[str, ...] = REQUIRED_METRIC_KEYS) -> Path:
    """Write ``metrics.json`` atomically (NaN/inf become ``null``).

    Every key of ``required`` (the plate's
    :data:`~snnctl.metrics.REQUIRED_METRIC_KEYS` by default) must be present,
    except in an incomplete run (``completed`` False, which must be given, with ``seed``,
    ``controller``, ``mode``): its missing metrics are written as ``null``. Raises
    ``ValueError`` naming the missing keys otherwise.
    """
    body = dict(metrics)
    if body.get("completed") is False:
        lacking_meta = [k for k in META_KEYS if k not in body]
        if lacking_meta:
            raise ValueError(f"metrics lack key(s) {lacking_meta}")
        for key in required:
            body.setdefault(key, None)
    missing = [k for k in required if k not in body]
    if missing:
        raise ValueError(f"metrics lack key(s) {missing}")
    return atomic_write_json(path, _sanitise(body))


def read_metrics_json(path: PathLike, required: tuple[str, ...] = REQUIRED_METRIC_KEYS
                      ) -> dict[str, Any]:
    """Read ``metrics.json``. Raises ``ValueError`` if it is not valid JSON, not an object, or
    lacks a ``required`` key (a plate run's by default); ``FileNotFoundError`` if it does not
    exist."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: top level must be a JSON object, got {type(data).__name__}")
    missing = [k for k in required if k not in data]
    if missing:
        raise ValueError(f"{path}: lacks key(s) {missing}")
    return data


def evaluate_run(run_dir: PathLike, params: MetricsParams, *, meta: Mapping[str, Any]
                 ) -> dict[str, Any]:
    """The evaluator of a run folder: score its ``trajectory.csv`` with
    :func:`~snnctl.metrics.compute_metrics` and write ``metrics.json``.

    Returns the metrics. Raises what :func:`read_trajectory_csv` and ``compute_metrics``
    raise (e.g. ``ValueError`` for an evaluation window shorter than ``params.nperseg``; the
    caller may then write :func:`~snnctl.metrics.incomplete_metrics`).
    """
    run = Path(run_dir)
    metrics = compute_metrics(read_trajectory_csv(run / TRAJECTORY_FILE), params, meta=meta)
    write_metrics_json(run / METRICS_FILE, metrics)
    return metrics
