"""Finding and reading the run folders a comparison averages (:mod:`.compare`).

A run folder is any folder holding ``metrics.json``; each path given is a run folder or is
searched recursively for them (a Hydra sweep folder). Folders that look like runs (a
``.hydra/`` or ``trajectory.csv``) but have no ``metrics.json`` are runs that failed. A folder
holding ``learning_curve.json`` is a learning-curve job (:mod:`.curves`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from snnctl.runfiles import (
    HYDRA_DIR,
    METRICS_FILE,
    TRAJECTORY_FILE,
    read_metrics_json,
    read_trajectory_csv,
)

BASE_GROUP_KEY = "controller"
"""Runs are always grouped by this metrics key first."""
MISSING_VALUE = "n/a"
"""Group value of a run that lacks a group-by key."""
OVERRIDES_FILE = "overrides.yaml"
"""Hydra's list of command-line overrides inside ``.hydra/``."""
SKIP_DIRS = (HYDRA_DIR, "plots", "tb")
"""Sub-folders never searched for runs."""
LEARNING_CURVE_FILE = "learning_curve.json"
"""A learning-curve job's record in its folder (its presence makes a folder a curve job)."""
STATUS_OK, STATUS_INCOMPLETE, STATUS_FAILED = "ok", "incomplete", "failed"
"""Run statuses: averaged; interrupted (``completed: false``); unreadable or missing files."""

@dataclass
class RunRecord:
    """One run folder as found by the comparison."""

    path: Path
    status: str
    reason: str = ""
    metrics: dict[str, Any] = field(default_factory=dict)
    overrides: dict[str, str] = field(default_factory=dict)
    trajectory: dict[str, np.ndarray] | None = None
    group: tuple[str, ...] = ()


def _is_candidate(d: Path) -> bool:
    return ((d / METRICS_FILE).is_file() or (d / TRAJECTORY_FILE).is_file()
            or (d / HYDRA_DIR).is_dir())


def discover(paths: Sequence[Path]) -> tuple[list[Path], list[Path]]:
    """(run folders, learning-curve job folders) under ``paths`` (each such a folder or
    searched recursively), sorted, unique. A job's evaluation runs are read with its job
    (:mod:`.curves`), not as runs of their own.

    Raises ``ValueError`` for a path that does not exist or is not a folder.
    """
    runs: dict[Path, None] = {}
    jobs: dict[Path, None] = {}
    for p in paths:
        p = Path(p)
        if not p.is_dir():
            raise ValueError(f"{p} is not a folder (give run or sweep folders)")
        stack = [p]
        while stack:
            d = stack.pop()
            if is_curve_job(d):
                jobs[d.resolve()] = None
                continue
            if _is_candidate(d):
                runs[d.resolve()] = None
                continue
            for child in sorted(d.iterdir()):
                if child.is_dir() and child.name not in SKIP_DIRS:
                    stack.append(child)
    return sorted(runs), sorted(jobs)


def find_run_dirs(paths: Sequence[Path]) -> list[Path]:
    """Run folders under ``paths`` (:func:`discover`'s first list)."""
    return discover(paths)[0]


def _unquote(s: str) -> str:
    s = s.strip()
    if len(s) >= 2 and s[0] == s[-1] == "'":
        return s[1:-1].replace("''", "'")
    if len(s) >= 2 and s[0] == s[-1] == '"':
        return s[1:-1].replace('\\"', '"').replace("\\\\", "\\")
    return s


def read_overrides(run_dir: Path) -> dict[str, str]:
    """``{key: value}`` of the Hydra overrides of a run (``{}`` without the file).

    Hydra writes ``.hydra/overrides.yaml`` as a YAML list of ``key=value`` strings; the
    prefixes ``+``, ``++`` and ``~`` are dropped from the key.
    """
    path = Path(run_dir) / HYDRA_DIR / OVERRIDES_FILE
    if not path.is_file():
        return {}
    out: dict[str, str] = {}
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
    dotted suffix when unique), else — for the controller of a run that wrote no metrics —
    the ``controller.name`` of its Hydra config, else :data:`MISSING_VALUE`."""
    if key in rec.metrics and not isinstance(rec.metrics[key], (dict, list)):
        return str(rec.metrics[key])
    if key in rec.overrides:
        return rec.overrides[key]
    matches = [k for k in rec.overrides if k.endswith("." + key)]
    if len(matches) == 1:
        return rec.overrides[matches[0]]
    if key == BASE_GROUP_KEY:
        cfg = read_hydra_yaml(rec.path, "config.yaml")
        ctrl = cfg.get("controller") if isinstance(cfg, dict) else None
        if isinstance(ctrl, dict) and isinstance(ctrl.get("name"), str):
            return ctrl["name"]
    return MISSING_VALUE


def group_label(keys: Sequence[str], values: Sequence[str]) -> str:
    """Human label of a group: the controller, then ``key=value`` of the other keys — or,
    for a value that names the controller itself or a variant of it (``method=ppo_matched``
    of controller ``ppo``), the value alone in its place."""
    head, rest = values[0], []
    for k, v in zip(keys[1:], values[1:]):
        if v == head or v.startswith(head + "_"):
            head = v
        else:
            rest.append(f"{k}={v}")
    return ", ".join([head] + rest)


def is_curve_job(folder: Path) -> bool:
    """A folder holding :data:`LEARNING_CURVE_FILE`, or a Hydra job of a learning-curve
    sweep that stopped before writing it."""
    folder = Path(folder)
    if (folder / LEARNING_CURVE_FILE).is_file():
        return True
    cfg = read_hydra_yaml(folder, "config.yaml")
    return isinstance(cfg, dict) and isinstance(cfg.get("learning_curve"), dict)


def read_hydra_yaml(folder: Path, name: str) -> Any:
    """A Hydra record of a job folder (``.hydra/<name>``), read as plain YAML data (no tags,
    nothing run); None when absent or unreadable."""
    path = Path(folder) / HYDRA_DIR / name
    if not path.is_file():
        return None
    try:
        return yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        return None
